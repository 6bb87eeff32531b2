"""Pieces of the online loop-closure detector (`loop_closure.py`) that are not place recognition:
`odometry` (KISS-ICP poses from raw scans, optional), `yaw` (relative yaw of two BEV images), `icp`
(geometric verification of a candidate), `learner` (online learning beside the queries)."""
