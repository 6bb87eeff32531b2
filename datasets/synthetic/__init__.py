"""An embedded, procedurally generated LiDAR world standing in for the paper's six datasets (Sec. V-A, Table I).

    from datasets.synthetic import ENVIRONMENTS, DEFAULT_SETTINGS, generate_world
    layout = generate_world('.cache/world', {'seed': 0, 'azimuth_scale': 0.4}, workers=2)  # the CPU demo
    seq = datasets.kitti.KittiSequence(layout['roads']['root'], layout['roads']['train'])

ENVIRONMENTS   the six environments in protocol order: roads, campus, city, garden, forest, aerial
DEFAULT_SETTINGS  every generation setting with its default (units and ranges in world.py)
generate_world  writes <out_dir>/<env>/ in the KITTI odometry layout, skipping environments already
                generated with the same settings
sensor_scan    one scan of an environment (native resolution by default), for sensor calibration
odometry_scans  the scans between two saved frames, for LiDAR odometry (never written)
build_scene, session_trajectory  a session's geometry and poses without writing anything
session_trajectories  every session's poses and times (no ray casting: prepare.py --stats)

Modules: sensors (beam patterns, measurement noise), scene (primitives, ground), raycast (vectorised
casting), route (loops, sessions, poses, times), layout (terrain, placement), objects (buildings, trees,
cars, ...), environments (the six recipes), world (generation on disk).
"""
from datasets.synthetic.world import (DEFAULT_SETTINGS, ENVIRONMENTS, build_scene, generate_world,
                                      odometry_scans, sensor_scan, session_trajectories, session_trajectory,
                                      validate_settings)

__all__ = ['DEFAULT_SETTINGS', 'ENVIRONMENTS', 'build_scene', 'generate_world', 'odometry_scans', 'sensor_scan',
           'session_trajectories', 'session_trajectory', 'validate_settings']
