"""`make slam-demo`: OCLPlace as the loop-closure detector of a LiDAR SLAM front end, on the synthetic world.

For each environment (default: every shifted one, i.e. not the pre-training environment, with single-scan BEV
images), with KISS-ICP odometry on the raw scans (`pip install kiss-icp`; without it the ground-truth poses
stand in, and a line and the rows that rest on the odometry say so) and no ground truth in the loop. The world saves a scan every 2 m; the
odometry also sees --odometry-substeps - 1 scans cast in between (datasets.synthetic.odometry_scans), as a
front end sees every scan of its sensor (3 by default; 15 and a lighter KISS-ICP map in the handheld forest,
HANDHELD below), while only the saved scans are keyframes of the detector:
  * OCLPlace online: the environment's training sequence streams first as an earlier session (learning only,
    not scored), then each test sequence as a session of its own, learning online (loop_closure.learning=sync
    here, so the numbers are reproducible; a SLAM system runs it in the background, see the lag below);
  * the frozen offline model: the same detector with learning off, on the same odometry poses;
  * Scan Context (models/scan_context.py) with the same exclusion window and the same ICP verification;
  * MapClosures (`pip install map-closures`), the KISS-ICP authors' detector, on local maps of the same
    odometry; it closes local maps, not scans, so its row is scored per local map (a map's decision is its
    closure with the most inliers, true when its relative pose is within the revisit radius of the true one;
    a map is a revisit when one of its scans is).
Each scan's decision is its nearest verified closure; precision, recall and F1 against the ground truth follow
metrics.detection_scores (revisit radius, exclusion window and min_support of the environment's eval block),
averaged over the test sequences. Then: latency percentiles per stage, how far background learning falls behind a 10 Hz
stream (one test sequence replayed at 10 Hz), and a plot of each environment's first test trajectory with
true and false closures.

    python slam_demo.py                                      # CPU preset, pre-trains once into runs/slam_demo
    python slam_demo.py --envs campus --checkpoint runs/pretrain/model.pth
"""
from __future__ import annotations

import argparse
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

import metrics
from datasets.protocol import open_sequences, synthetic_source
from datasets.synthetic import odometry_scans
from loop_closure import STAGES, LoopDetector
from models.bevplace import build_model, load_weights
from slam.icp import downsample, icp, yaw_pose
from slam.odometry import kiss_icp_available
from utils import slam_report
from utils.config import load_config, split_args
from utils.io import atomic_write_json, git_revision
from utils.runtime import machine, script_main, set_threads

PRESET = 'configs/cpu.yaml'
# Odometry where the defaults (--odometry-substeps 4, loop_closure.kiss_icp) lose track: forest is a handheld
# walk whose attitude jitters by degrees between scans 0.5 m apart (roll/pitch/yaw std 6/8/10 deg over 3 m),
# which KISS-ICP follows only on every scan of its 10 Hz sensor (16 per 2 m frame at 1.2 m/s). Its map is
# kept to 40 m and 5 points per voxel so that the 16 registrations of a frame take about a second on 1 thread
# (REPRODUCE.md, Beyond the paper). --odometry-substeps given on the command line applies to every environment;
# key=value arguments win over these settings, config files do not (every file applies before every override).
HANDHELD = {'forest': (16, ['loop_closure.kiss_icp.max_range_m=40.0', 'loop_closure.kiss_icp.max_points_per_voxel=5'])}
MAP_TRAVEL_M = 40.0  # MapClosures: a new local map this far from the last one's origin (the BEV's half width)
SC_THRESHOLD = 0.4   # Scan Context distance accepted as a candidate (its usual operating point, 0.3-0.5)
GT_ODOMETRY = ' (ground-truth odometry)'  # on the rows whose scores rest on the odometry, without kiss-icp


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=' '.join(__doc__.split('\n\n')[0].split()))  # the first paragraph
    p.add_argument('args', nargs='*', metavar='CONFIG.yaml | key=value',
                   help=f'config files and overrides (default: {PRESET}), e.g. loop_closure.top_k=5')
    p.add_argument('--checkpoint', default='', help='offline model (default: train_offline.py into --out once)')
    p.add_argument('--envs', nargs='*', default=None, help='environments (default: every shifted one)')
    p.add_argument('--out', default='runs/slam_demo', help='folder for results.json and trajectories.png')
    p.add_argument('--odometry-substeps', type=int, default=None, metavar='K',
                   help='KISS-ICP sees K scans per saved 2 m frame: K - 1 cast in between (default 4: 0.5 m '
                        'apart, 16 in the handheld forest; 1: the saved frames only)')
    return p.parse_intermixed_args(argv)


def odometry_settings(env: str, substeps: int | None) -> tuple[int, list[str]]:
    """(scans per saved frame that KISS-ICP sees, config overrides of its settings) in env: HANDHELD's where it
    lists env, else 4 and none; a given substeps (--odometry-substeps) wins."""
    default, kiss_overrides = HANDHELD.get(env, (4, []))
    return substeps or default, list(kiss_overrides)


def detector_config(files: list[str], overrides: list[str], env: str, env_eval: dict) -> list[str]:
    """The config arguments of env's detectors: the files, env's odometry settings, the command line's
    overrides (which win over them), then env's name and exclusion window."""
    return [*files, *odometry_settings(env, None)[1], *overrides, f'loop_closure.environment={env}',
            f'loop_closure.exclusion_s={env_eval["exclusion_s"]}']


def offline_model(files: list[str], overrides: list[str], out: Path) -> Path:
    """The pre-trained network: trained once with the given config into <out>/pretrain."""
    run = out / 'pretrain'
    if not (run / 'done').is_file():
        print(f'no offline model yet: running train_offline.py into {run}', flush=True)
        cmd = [sys.executable, 'train_offline.py', '--resume', *files, *overrides, f'pretrain.run_dir={run}']
        if subprocess.run(cmd).returncode != 0:
            raise SystemExit(f'error: train_offline.py failed (log: {run / "log.txt"})')
    return run / 'model.pth'


def stream(detector: LoopDetector, seq, poses: np.ndarray | None, between=None, label: str = '') -> np.ndarray:
    """Every scan of seq through the detector (poses None: its odometry); returns (N,) the database frame each
    scan was closed with (nearest verified closure, -1: none). between(i) -> [(points, stamp)]: the sensor's
    scans between saved scans i - 1 and i, which only the odometry sees (detector.track)."""
    match = np.full(len(seq), -1, dtype=np.int64)
    for i in tqdm(range(len(seq)), desc=f'{seq.name} {label}', unit='scan', leave=False,
                  disable=not detector.cfg['progress']):
        for points, stamp in (between(i) if between is not None else ()):
            detector.track(points, stamp)
        closures = detector.add(seq.points(i), float(seq.times[i]), None if poses is None else poses[i])
        verified = [c for c in closures if c.verified]
        if verified:
            match[i] = verified[0].match_id
    return match


def scan_context_run(seq, cfg: dict, sc) -> np.ndarray:
    """Scan Context top-1 within the exclusion window (methods.scan_context settings), verified by the
    detector's ICP (yaw from its column shift)."""
    lc, v = cfg['loop_closure'], cfg['loop_closure']['verify']
    settings = {k: x for k, x in cfg['methods']['scan_context'].items() if k != 'num_candidates'}
    db, scans = sc.ScanContextDatabase(), []
    match = np.full(len(seq), -1, dtype=np.int64)
    for i in range(len(seq)):
        points = seq.points(i)
        desc = sc.scan_context(points, **settings)
        searchable = int(np.searchsorted(seq.times[:i], seq.times[i] - lc['exclusion_s'], side='left'))
        j, dist, shift = db.query(desc, searchable, cfg['methods']['scan_context']['num_candidates'])
        scans.append(downsample(points, v['voxel_m'], v['max_range_m'], v['max_points'], v['ground_m']))
        db.add(desc)
        if j >= 0 and dist <= SC_THRESHOLD:
            yaw = 360.0 * shift / desc.shape[1]
            reg = icp(scans[i], scans[j], yaw_pose(yaw), v['iterations'], v['max_corr_m'], v['inlier_m'])
            if reg.fitness >= v['min_fitness'] and reg.rmse_m <= v['max_rmse_m'] and \
                    reg.translation_m <= v['max_translation_m']:
                match[i] = j
    return match


def map_closures_run(seq, odom: np.ndarray, gt: np.ndarray, env_eval: dict) -> dict:
    """MapClosures on local maps, scored per local map. The maps are built as in the authors' pipeline
    (map_closures/pipeline.py, version 2.2): a map is closed once the odometry is MAP_TRAVEL_M from its origin,
    and the next one starts with the points of the closed map that lie within MAP_TRAVEL_M of its new origin
    (overlapping maps). The pipeline uses KISS-ICP's max range (100 m) as that distance; the synthetic test
    sessions turn back within 100 m, so they would hold one or two maps. A map is a revisit when one of its
    scans lies within the radius of an older map's scan: eval.min_support applies to scans, not maps, so this
    row counts no marginal revisits. Scored as detection_scores scores scans, with maps as the unit: a map's
    decision is its closure with the most inliers (to an older map): a TP when its pose is within the radius
    of the true one and the two maps are a revisit of each other, `ignored` when the pose is right but they
    are not (neighbours inside the exclusion window), else an FP; a revisit map without a decision is an FN."""
    from map_closures.config import MapClosuresConfig
    from map_closures.map_closures import MapClosures
    closer, cfg = MapClosures(MapClosuresConfig()), MapClosuresConfig()
    maps, start, parts = [], 0, []  # maps: scan index ranges [start, end); parts: the open map's points
    best = {}  # query map -> (inliers, match map, (4, 4) pose) of its closure with the most inliers
    for i in range(len(seq)):
        rel = np.linalg.inv(odom[start]) @ odom[i]  # local map frame <- scan i
        p = seq.points(i)[:, :3].astype(np.float64)
        parts.append(p @ rel[:3, :3].T + rel[:3, 3])
        if np.linalg.norm(rel[:3, 3]) > MAP_TRAVEL_M or i == len(seq) - 1:
            points = np.concatenate(parts)
            for c in closer.get_closures(len(maps), points):
                a = max(c.source_id, c.target_id)
                if c.number_of_inliers > cfg.inliers_threshold and c.number_of_inliers > best.get(a, (-1,))[0]:
                    best[a] = (c.number_of_inliers, min(c.source_id, c.target_id), np.asarray(c.pose))
            maps.append((start, i + 1))
            near = np.linalg.norm(points - rel[:3, 3], axis=1) <= MAP_TRAVEL_M
            to_new = np.linalg.inv(rel)  # the next map's frame (scan i) <- this map's frame
            start, parts = i, [points[near] @ to_new[:3, :3].T + to_new[:3, 3]]
    radius, exclusion = env_eval['revisit_radius_m'], env_eval['exclusion_s']
    t, pos = seq.times, gt[:, :3, 3]
    pair = np.zeros((len(maps), len(maps)), bool)  # [a, b]: a scan of map a lies within the radius of a scan
    for a, (s0, s1) in enumerate(maps):            # of the older map b, outside the exclusion window
        for b, (r0, r1) in enumerate(maps[:a]):
            d = np.linalg.norm(pos[s0:s1, None] - pos[None, r0:r1], axis=2)  # (n, m) m
            gap = t[s0:s1, None] - t[None, r0:r1] > exclusion
            pair[a, b] = bool((d[gap] <= radius).any())
    revisit = pair.any(axis=1)
    tp = fp = ignored = 0
    for a, (_, b, pose) in best.items():
        true_rel = np.linalg.inv(gt[maps[b][0]]) @ gt[maps[a][0]]  # map b <- map a, ground truth
        ok = np.linalg.norm(pose[:3, 3] - true_rel[:3, 3]) <= radius or \
            np.linalg.norm(np.linalg.inv(pose)[:3, 3] - true_rel[:3, 3]) <= radius  # either pose direction
        # a right pose between maps that are no revisit of each other (neighbours inside the exclusion
        # window, which the scan detectors never match) counts nowhere, as detection_scores' marginal ones
        tp, fp, ignored = tp + (ok and pair[a, b]), fp + (not ok), ignored + (ok and not pair[a, b])
    fn = int(np.count_nonzero(revisit)) - sum(a in best for a in np.flatnonzero(revisit).tolist())
    return {'tp': tp, 'fp': fp, 'fn': fn, 'ignored': ignored, 'precision': tp / (tp + fp) if tp + fp else 0.0,
            'recall': tp / (tp + fn) if tp + fn else 0.0, 'f1': 2 * tp / (2 * tp + fp + fn) if tp else 0.0,
            'maps': len(maps), 'map_scans': [list(m) for m in maps]}  # [start, end) scan indices per map


def paced_lag(ckpt: Path, config: list[str], seq, poses: np.ndarray, hz: float = 10.0) -> dict:
    """One sequence fed at `hz` scans per second with background learning: how far learning falls behind."""
    detector = LoopDetector.from_checkpoint(ckpt, *config, 'loop_closure.learning=background')
    t0 = time.perf_counter()
    for i in range(len(seq)):
        points = seq.points(i)
        time.sleep(max(0.0, t0 + i / hz - time.perf_counter()))
        detector.add(points, float(seq.times[i]), poses[i])
    behind = time.perf_counter()
    detector.drain()  # the frames queued at the last scan; close then also ends the session (not timed)
    lag = detector.lag()
    lag['catch_up_s'] = time.perf_counter() - behind  # time the learner needed after the last scan
    detector.close()
    return lag


def plot(out: Path, panels: list[tuple[str, np.ndarray, np.ndarray, np.ndarray, float]]) -> None:
    """One panel per environment: ground-truth and odometry trajectory, true closures green, false red."""
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(1, len(panels), figsize=(5 * len(panels), 5), squeeze=False)
    for ax, (name, gt, odom, match, radius) in zip(axes[0], panels):
        ax.plot(gt[:, 0], gt[:, 1], color='0.3', lw=1, label='ground truth')
        ax.plot(odom[:, 0], odom[:, 1], color='tab:blue', lw=0.8, ls='--', label='odometry (aligned at scan 0)')
        for i in np.flatnonzero(match >= 0):
            true = np.linalg.norm(gt[i] - gt[match[i]]) <= radius
            ax.plot(*np.stack([gt[i, :2], gt[match[i], :2]]).T, color='tab:green' if true else 'tab:red', lw=1.5)
        ax.set_title(f'{name}: true (green) and false (red) closures')
        ax.set_aspect('equal')
        ax.legend(loc='best', fontsize=7)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110, bbox_inches='tight')
    plt.close(fig)


def aligned_positions(odom: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """(N, 3) world positions of odometry poses (N, 4, 4), their first pose placed at the ground truth's
    (N, 4, 4) first pose. KISS-ICP starts at the identity; without kiss-icp the odometry is the ground truth
    itself, already in the world frame."""
    return (gt[0] @ np.linalg.inv(odom[0]) @ odom)[:, :3, 3]


def odometry_error(odom: np.ndarray, gt: np.ndarray) -> dict:
    """Position error (m) of the odometry against the ground truth, aligned at scan 0: the largest and the last.
    KISS-ICP loses track where the heading flips between two saved scans (the synthetic sessions' U-turns),
    and this says so."""
    err = np.linalg.norm(aligned_positions(odom, gt) - gt[:, :3, 3], axis=1)
    return {'max_m': float(err.max()), 'final_m': float(err[-1])}


def mean_row(rows: list[dict]) -> dict:
    return {k: float(np.mean([r[k] for r in rows])) for k in ('precision', 'recall', 'f1')}


def main(argv=None) -> None:
    args = parse_args(argv)
    files, overrides = split_args(args.args)
    files = files or [PRESET]
    cfg = load_config(files, overrides)
    set_threads(cfg['num_threads'])
    out = Path(args.out)
    block = cfg['synthetic']
    single = [e for e in block['order'] if block['environments'][e]['aggregate'] == 1]  # one scan per image
    envs = args.envs or single[1:]  # default: every shifted environment
    unknown = [e for e in envs if e not in single]
    if unknown:  # checked, like the two below, before the offline model is trained
        raise SystemExit(f'error: --envs {" ".join(unknown)}: not a single-scan environment of the protocol '
                         f'(choose from {", ".join(single)})')
    if args.odometry_substeps is not None and args.odometry_substeps < 1:
        raise SystemExit(f'error: --odometry-substeps must be >= 1, got {args.odometry_substeps}')
    if args.checkpoint:  # missing, unreadable or another network: CheckpointError names the file
        load_weights(build_model(cfg['model']), args.checkpoint)
    ckpt = Path(args.checkpoint) if args.checkpoint else offline_model(files, overrides, out)
    kiss = kiss_icp_available()
    # scans per saved frame the odometry sees: without kiss-icp only the saved frames' ground-truth poses
    substeps = {env: odometry_settings(env, args.odometry_substeps)[0] if kiss else 1 for env in envs}
    print('odometry: KISS-ICP on the raw scans, ' + ', '.join(f'{k} per saved frame in {e}'
                                                              for e, k in substeps.items())
          if kiss else 'odometry: kiss-icp is not installed (pip install kiss-icp): the ground-truth poses stand in')
    world = synthetic_source(cfg)['world']

    def between(env: str, seq):
        """The odometry's scans between saved frames of seq (session = its sequence number), or None."""
        if substeps[env] == 1:
            return None
        return lambda i: odometry_scans(env, world, int(seq.seq), i, substeps[env])
    try:
        import models.scan_context as sc
    except ImportError:
        sc = None
        print('Scan Context: not available (models/scan_context.py is missing)')
    try:
        import map_closures  # noqa: F401
        mapc = True
    except ImportError:
        mapc = False
        print('MapClosures: not installed (pip install map-closures): its column is left out')

    # The online learner forms its pairs at odometry positions and MapClosures builds its local maps from them;
    # the frozen model and Scan Context never read the odometry.
    label = '' if kiss else GT_ODOMETRY
    online_row, mapc_row = 'OCLPlace online' + label, 'MapClosures (per local map)' + label
    rows = {online_row: {}, 'frozen offline': {}, 'Scan Context': {}, mapc_row: {}}
    latency, panels, lag, drift, kiss_settings = [], [], None, {}, {}
    t_start = time.time()
    for env in envs:
        ev = block['environments'][env]['eval']
        config = detector_config(files, overrides, env, ev)
        train, tests, _ = open_sequences(cfg, [env])[env]
        online = LoopDetector.from_checkpoint(ckpt, *config, 'loop_closure.learning=sync')
        kiss_settings[env] = online.cfg['loop_closure']['kiss_icp']
        frozen = LoopDetector.from_checkpoint(ckpt, *config, 'loop_closure.learning=frozen')
        # an earlier session: learning only, not scored
        stream(online, train, None if kiss else train.poses, between(env, train), 'OCLPlace online (training)')
        per = {k: [] for k in rows}
        for s, seq in enumerate(tests):
            print(f'{env}: {seq.name} ({len(seq)} scans)', flush=True)
            online.new_session()
            frozen.new_session()
            gt = seq.poses[:, :3, 3]
            match = stream(online, seq, None if kiss else seq.poses, between(env, seq), 'OCLPlace online')
            odom = online.db.poses[:len(seq)].copy()  # the detector's odometry, reused by the other rows
            drift[seq.name] = error = odometry_error(odom, seq.poses)  # name: '<env>/<sequence>'
            print(f'{seq.name}: odometry error {error["max_m"]:.1f} m at most', flush=True)
            score = lambda m: metrics.detection_scores(m, gt, seq.times, ev['revisit_radius_m'],  # noqa: E731
                                                       ev['exclusion_s'], ev['fp_radius_m'], ev['min_support'])
            per[online_row].append(score(match))
            per['frozen offline'].append(score(stream(frozen, seq, odom, label='frozen offline')))
            if sc is not None:
                per['Scan Context'].append(score(scan_context_run(seq, online.cfg, sc)))
            if mapc:
                per[mapc_row].append(map_closures_run(seq, odom, seq.poses, ev))
            if s == 0:
                panels.append((env, gt, aligned_positions(odom, seq.poses), match, ev['revisit_radius_m']))
                if lag is None:
                    print(f'replaying {seq.name} at 10 Hz with background learning ...', flush=True)
                    lag = paced_lag(ckpt, config, seq, odom)
        latency.append(online.timings.rows())  # (scans, STAGES) s
        online.close()
        for k, v in per.items():
            if v:
                rows[k][env] = mean_row(v)

    # ==== report ====
    times = np.concatenate(latency)
    per_stage = {s: 1e3 * times[:, i] for i, s in enumerate(STAGES)}
    per_stage['query (BEV + descriptor + search)'] = sum(per_stage[s] for s in ('bev', 'descriptor', 'search'))
    plot(out / 'trajectories.png', panels)
    record = {
        'checkpoint': str(ckpt), 'envs': envs, 'odometry': 'kiss_icp' if kiss else 'ground truth',
        'odometry_substeps': substeps, 'kiss_icp': kiss_settings,
        'scores': rows, 'latency_ms': {s: {'p50': float(np.percentile(v, 50)), 'p95': float(np.percentile(v, 95))}
                                       for s, v in per_stage.items()},
        'lag': lag, 'odometry_error_m': drift, 'time_s': time.time() - t_start, 'git': git_revision(),
        'machine': machine()}
    atomic_write_json(out / 'results.json', record)
    print('\n' + slam_report.markdown(record))
    print(f'\nwrote {out / "results.json"} and {out / "trajectories.png"} ({(time.time() - t_start) / 60:.1f} min)')


if __name__ == '__main__':
    script_main(main)
