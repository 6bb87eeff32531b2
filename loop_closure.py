"""Online loop-closure detection for a SLAM pipeline with OCLPlace (the dashed box of the paper's Fig. 1).

    detector = LoopDetector.from_checkpoint('runs/pretrain/model.pth', 'configs/cpu.yaml', 'loop_closure.top_k=5')
    for points, stamp in scans:                      # (M, >=3) sensor-frame points, seconds
        for c in detector.add(points, stamp):        # pose=None: KISS-ICP odometry (or pass a (4, 4) pose)
            if c.verified:
                graph.add_edge(c.query_id, c.match_id, c.pose)   # match <- query, from ICP
    detector.track(points, stamp)                    # a scan between keyframes: KISS-ICP only
    detector.save('detector.pth')                    # database, memories, networks; LoopDetector.load(...)
    print(detector.latency(), detector.lag())
    detector.close()                                 # the stream's end (then new_session() to map another)

Per scan `add` runs, in this order: odometry (when no pose is given), the BEV image, the descriptor of the
query network, the search (L2 over database frames older than loop_closure.exclusion_s, the top_k nearest,
accepted when their distance is <= loop_closure.threshold), geometric verification of each accepted candidate
(BEV yaw estimate, slam/yaw.py, then ICP of the two stored scans, slam/icp.py), then the scan joins the
database and the answer is complete. Only then does the configured method (method.name, OCLPlace by default)
learn from the scan (slam/learner.py: inline or in a background thread), with odometry positions and closures
that ICP verified only, never ground truth. The query network is a copy of the learner's, refreshed every
loop_closure.publish_every optimiser steps, when the database is re-embedded with it (feature refreshing of
Sec. IV-B3 applied to the database), so database and query descriptors always come from one network.

The network, its BEV geometry and the protocol's data come from the checkpoint (utils.config.checkpoint_config);
the method, memories and online settings never do (they belong to the run that wrote it): configs/default.yaml,
then the config files and key=value words given to from_checkpoint, set them (its loop_closure block here).
`latency()` gives per-stage percentiles of the wall time per scan; `lag()` how far the background learner is
behind the stream; both over the last loop_closure.report_window scans (utils.window: memory that stops growing).
"""
from __future__ import annotations

import copy
import threading
import time
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np
import torch
from scipy.spatial import cKDTree

from datasets.protocol import bev_settings
from datasets.stream import Frame
from methods import get_method
from methods.base import numpy_tree
from models.bev import bev_image
from models.bevplace import build_model, embed_images, load_weights
from slam.icp import downsample, icp, yaw_pose
from slam.learner import OnlineLearner
from slam.odometry import KissOdometry, kiss_icp_available
from slam.yaw import relative_yaw
from utils.config import ConfigError, checkpoint_config, load_config, origin, split_args, stored_config
from utils.io import CheckpointError, atomic_torch_save, torch_load
from utils.runtime import resolve_device
from utils.window import Window

STAGES = ('odometry', 'bev', 'descriptor', 'search', 'verification', 'learning')
QUERY_STAGES = ('bev', 'descriptor', 'search')  # the query latency of the target
FORMAT = 1  # layout of a saved detector


@dataclass
class Closure:
    query_id: int        # index of the query scan (0, 1, ... in the order of add)
    match_id: int        # index of the matched database scan
    query_stamp: float   # s
    match_stamp: float   # s
    distance: float      # L2 descriptor distance, [0, 2]
    yaw_deg: float       # BEV estimate of the yaw from the query's sensor frame to the match's, (-180, 180]
    verified: bool       # passed geometric verification (always True when loop_closure.verify.enabled is off;
                         # the learner then takes no loop from it: it learns loops from ICP only)
    fitness: float       # ICP inlier share (nan without verification)
    rmse_m: float        # ICP inlier RMS distance, m (nan without verification)
    pose: np.ndarray | None  # (4, 4) match <- query from ICP; None without verification


_CLOSURE_FIELDS = [f.name for f in fields(Closure) if f.name != 'pose']


def _closures_state(closures: list[Closure]) -> dict:
    """Closures as one array per field (what a weights_only checkpoint holds); a missing pose is NaN."""
    state = {k: np.array([getattr(c, k) for c in closures], dtype=np.bool_ if k == 'verified' else
                         np.int64 if k.endswith('_id') else np.float64) for k in _CLOSURE_FIELDS}
    state['pose'] = np.array([np.full((4, 4), np.nan) if c.pose is None else c.pose for c in closures],
                             dtype=np.float64).reshape(-1, 4, 4)
    return state


def _closures_of(state: dict) -> list[Closure]:
    """The inverse of _closures_state."""
    rows = zip(*(state[k].tolist() for k in _CLOSURE_FIELDS), state['pose'])
    return [Closure(**dict(zip(_CLOSURE_FIELDS, row[:-1])), pose=None if np.isnan(row[-1]).all() else row[-1])
            for row in rows]


class Database:
    """Every added scan: descriptor, BEV image, stamp, pose and the downsampled scan for verification, in
    arrays that double when full (a reader holding an old array still sees its rows)."""

    def __init__(self, desc_dim: int, image_size: int):
        self.size = 0
        self.desc = np.zeros((64, desc_dim), np.float32)
        self.sq_norm = np.zeros(64, np.float32)  # |desc|^2, for the distance by one matrix product
        self.images = np.zeros((64, image_size, image_size), np.uint8)
        self.stamps = np.zeros(64)
        self.poses = np.zeros((64, 4, 4))
        self.scans: list[np.ndarray] = []  # (n_i, 3) float32 each

    def append(self, desc: np.ndarray, image: np.ndarray, stamp: float, pose: np.ndarray, scan: np.ndarray) -> None:
        if self.size == len(self.stamps):
            for name in ('desc', 'sq_norm', 'images', 'stamps', 'poses'):
                old = getattr(self, name)
                grown = np.zeros((2 * len(old), *old.shape[1:]), old.dtype)
                grown[:len(old)] = old
                setattr(self, name, grown)
        i = self.size
        self.desc[i], self.sq_norm[i] = desc, desc @ desc
        self.images[i], self.stamps[i], self.poses[i] = image, stamp, pose
        self.scans.append(scan)
        self.size += 1

    def set_desc(self, desc: np.ndarray) -> None:
        self.desc[:len(desc)], self.sq_norm[:len(desc)] = desc, np.einsum('nd,nd->n', desc, desc)

    def state_dict(self) -> dict:
        n = self.size
        return {'desc': self.desc[:n], 'images': self.images[:n], 'stamps': self.stamps[:n], 'poses': self.poses[:n],
                'scan_points': np.concatenate(self.scans) if self.scans else np.zeros((0, 3), np.float32),
                'scan_sizes': np.array([len(s) for s in self.scans], dtype=np.int64)}

    def load_state_dict(self, sd: dict) -> None:
        self.__init__(sd['desc'].shape[1], sd['images'].shape[1])
        splits = np.cumsum(sd['scan_sizes'])[:-1]
        for d, img, t, p, s in zip(sd['desc'], sd['images'], sd['stamps'], sd['poses'],
                                   np.split(sd['scan_points'], splits) if len(sd['stamps']) else []):
            self.append(d, img, float(t), p, s)


class LoopDetector:
    def __init__(self, cfg: dict, weights: dict, origins: dict | None = None):
        """origins: where each key of cfg was set (load_config's origins_out), for a config error to name."""
        self.cfg, self.lc = cfg, cfg['loop_closure']
        self.device = resolve_device(cfg)
        env = self.lc['environment'] or cfg[cfg['protocol']]['order'][0]
        bev = bev_settings(cfg, cfg[cfg['protocol']]['environments'][env])
        if bev['aggregate'] > 1:
            chosen = 'loop_closure.environment' if self.lc['environment'] else f'{cfg["protocol"]}.order'
            keys = (chosen, f'{cfg["protocol"]}.environments.{env}.aggregate')
            where = f'{origin(origins, *keys)}: ' if origins else ''
            which = '' if self.lc['environment'] else ' (its first environment: loop_closure.environment is empty)'
            raise ConfigError(f'{where}key {chosen}{which}: {env!r} aggregates {bev["aggregate"]} scans per image; '
                              'the detector takes one scan per add (set loop_closure.environment to another)')
        self.geometry = {'kind': bev['kind'], 'range_m': bev['range_m'], 'z_range_m': bev['z_range_m'],
                         'voxel_m': bev['voxel_m'], 'pixel_m': bev['pixel_m'],
                         **({'cap': bev['density_cap']} if bev['kind'] == 'density'
                            else {'height_clip_m': bev['height_clip_m']})}
        self.query_model = build_model(cfg['model'])
        self.query_model.load_state_dict(weights)
        self.query_model.to(self.device).eval()
        if cfg['channels_last']:  # NHWC weights beside the NHWC inputs, as run_ocl.py (the copies below inherit it)
            self.query_model.to(memory_format=torch.channels_last)
        size = 2 * round(bev['range_m'] / bev['pixel_m']) + 1
        self.db = Database(self.query_model.descriptor_dim, size)
        self.closures: list[Closure] = []
        window = self.lc['report_window']
        self.timings = Window(STAGES, window)  # per added scan: wall seconds of each stage
        self.track_s = Window(('seconds',), window)  # per tracked scan (track): wall seconds of its odometry
        self.closed = False  # close() ended the session: add and track wait for new_session
        self._lock = threading.Lock()  # query network and database descriptors change together (publish)
        self._odometry = None
        self._stamp = None  # of the last scan, added or tracked, of this session (after a load: the database's)
        if self.lc['odometry'] == 'kiss_icp':
            self._odometry = self._make_odometry(np.eye(4))
        self.last_pose = np.eye(4)
        self.session, self.first_id = 0, 0  # session number; learner frame id of this session's scan 0
        self.rng = np.random.default_rng(cfg['seed'])
        self.method = self.learner = None
        if self.lc['learning'] != 'frozen':
            model = copy.deepcopy(self.query_model).to(self.device)
            self._staging = copy.deepcopy(self.query_model)  # re-embeds the database off the query's lock
            self.method = get_method(cfg['method']['name'])(model, cfg, (size, size), self.device, self.rng)
            self.method.begin_env(0)
            self.learner = OnlineLearner(self.method, self.lc['learning'], cfg['ocl']['stream_batch'],
                                         self.lc['publish_every'], self.lc['max_lag_frames'], self._publish,
                                         window)

    # ---- construction ----
    @classmethod
    def from_checkpoint(cls, path: str | Path, *config: str) -> 'LoopDetector':
        """A detector with the network of checkpoint `path` (this repository's or the official BEVPlace++ file);
        `config`: YAML files and key=value overrides, as on the scripts' command lines."""
        files, overrides = split_args(list(config))
        stored = torch_load(path)
        trained = stored.get('config') if isinstance(stored, dict) else None
        origins: dict = {}
        cfg = checkpoint_config(path, trained, files, overrides, origins) if isinstance(trained, dict) \
            else load_config(files, overrides, origins_out=origins)
        model = build_model(cfg['model'])
        load_weights(model, path)
        return cls(cfg, model.state_dict(), origins)

    def _make_odometry(self, origin: np.ndarray) -> KissOdometry:
        k = self.lc['kiss_icp']
        return KissOdometry(k['max_range_m'], k['voxel_m'], k['max_points_per_voxel'], origin)

    def _pose(self, points: np.ndarray, stamp: float, pose: np.ndarray | None, caller: str = 'add') -> np.ndarray:
        if self.closed:
            raise RuntimeError(f'LoopDetector.{caller}: the detector was closed, which ended its session; '
                               'call new_session() to map another one')
        mode = self.lc['odometry']
        previous = self._stamp if self._stamp is not None else (
            self.db.stamps[self.db.size - 1] if self.db.size else None)
        if previous is not None and stamp < previous:
            raise ValueError(f'LoopDetector.{caller}: stamp {stamp} s precedes the previous scan\'s {previous} s')
        self._stamp = float(stamp)
        if pose is not None and mode != 'kiss_icp':
            return np.asarray(pose, dtype=np.float64)
        if pose is not None:
            raise ValueError(f'LoopDetector.{caller}: a pose was given but loop_closure.odometry is kiss_icp')
        if mode == 'given':
            raise ValueError(f'LoopDetector.{caller}: no pose given and loop_closure.odometry is given')
        if self._odometry is None:
            if not kiss_icp_available():
                raise ValueError(f'LoopDetector.{caller}: no pose given and kiss-icp is not installed '
                                 '(pip install kiss-icp, or pass each pose)')
            self._odometry = self._make_odometry(self.last_pose)
        return self._odometry.update(points, stamp)

    def track(self, points: np.ndarray, stamp: float) -> np.ndarray:
        """An odometry-only scan ((M, >=3) sensor-frame points, stamp s) -> its (4, 4) world <- sensor pose.

        KISS-ICP registers it; nothing is queried, stored or learnt. A front end that keeps one keyframe in
        several scans passes the others here: scan matching needs the overlap of neighbouring scans, and on
        keyframes 2 m apart it slips by one spacing along periodic facades. Timed as latency()'s `track`."""
        t0 = time.perf_counter()
        self.last_pose = self._pose(points, stamp, None, caller='track')
        self.track_s.append(time.perf_counter() - t0)
        return self.last_pose

    def new_session(self) -> None:
        """Start another mapping session (another sequence): an empty database, odometry from a new origin;
        the networks and the learner's memories carry over (each session is one environment id of the method,
        so pairs never join two sessions' coordinate frames). The old session ends as an environment of
        run_ocl.py does: its last, partial stream batch is learnt, then the method's end_env (OCLPlace's LTM
        consolidation, EWC++'s importance), then begin_env of the new one. After close() the session has
        already ended (and the background learner starts again)."""
        if self.method is not None and not self.closed:
            self.learner.flush()  # waits for the background learner; a publish re-embeds the old database
            self.method.end_env(self.session)
        with self._lock:
            self.first_id += self.db.size
            self.db = Database(self.db.desc.shape[1], self.db.images.shape[1])
        self.closures, self.last_pose, self._stamp = [], np.eye(4), None
        self._odometry = self._make_odometry(self.last_pose) if self.lc['odometry'] == 'kiss_icp' else None
        self.session += 1
        self.closed = False
        if self.method is not None:
            self.learner.start()
            self.method.begin_env(self.session)

    # ---- the stream ----
    def add(self, points: np.ndarray, stamp: float, pose: np.ndarray | None = None) -> list[Closure]:
        """Add one scan ((M, >=3) sensor-frame points, stamp s, optional (4, 4) world <- sensor pose) and return
        its closures with earlier scans, nearest first: the accepted top-k candidates, each marked verified
        or not."""
        t0 = time.perf_counter()
        pose = self.last_pose = self._pose(points, stamp, pose)
        t1 = time.perf_counter()
        image = bev_image(np.asarray(points)[:, :3], **self.geometry)
        t2 = time.perf_counter()
        qid = self.db.size
        with self._lock:
            q = embed_images(self.query_model, image[None], self.device, 1, precision=self.cfg['precision'],
                             channels_last=self.cfg['channels_last'])[0]
            t3 = time.perf_counter()
            candidates = self._search(q, stamp)
            t4 = time.perf_counter()
            scan = self._verify_scan(points)
            closures = [self._closure(qid, stamp, image, scan, m, d) for m, d in candidates]
            self.db.append(q, image, stamp, pose, scan)
        t5 = time.perf_counter()
        self.closures += closures
        if self.learner is not None:  # after the answer: learning never delays this query
            query = Frame(index=self.first_id + qid, image=image, position=pose[:3, 3].copy(), time=float(stamp),
                          env=self.session)
            # only closures ICP verified: with loop_closure.verify.enabled off every candidate is `verified`
            loops = [(query, self._placed_match(c, pose)) for c in closures
                     if c.verified and c.pose is not None and self.lc['learn_loops']]
            self.learner.submit(query, loops)
        self.timings.append(t1 - t0, t2 - t1, t3 - t2, t4 - t3, t5 - t4, time.perf_counter() - t5)  # STAGES
        return closures

    def _search(self, q: np.ndarray, stamp: float) -> list[tuple[int, float]]:
        """(database index, L2 distance) of the top_k nearest frames older than the exclusion window that pass
        the threshold, nearest first."""
        n = int(np.searchsorted(self.db.stamps[:self.db.size], stamp - self.lc['exclusion_s'], side='left'))
        if n == 0:
            return []
        d2 = self.db.sq_norm[:n] + q @ q - 2.0 * (self.db.desc[:n] @ q)
        k = min(self.lc['top_k'], n)
        top = np.argpartition(d2, k - 1)[:k]
        top = top[np.argsort(d2[top], kind='stable')]
        dist = np.sqrt(np.maximum(d2[top], 0.0))
        return [(int(i), float(d)) for i, d in zip(top, dist) if d <= self.lc['threshold']]

    def _verify_scan(self, points: np.ndarray) -> np.ndarray:
        v = self.lc['verify']
        if not v['enabled']:
            return np.zeros((0, 3), np.float32)
        return downsample(points, v['voxel_m'], v['max_range_m'], v['max_points'], v['ground_m'])

    def _closure(self, qid: int, stamp: float, image: np.ndarray, scan: np.ndarray, m: int, dist: float) -> Closure:
        v = self.lc['verify']
        yaw = relative_yaw(image, self.db.images[m])
        base = dict(query_id=qid, match_id=m, query_stamp=float(stamp), match_stamp=float(self.db.stamps[m]),
                    distance=dist, yaw_deg=yaw)
        if not v['enabled']:
            return Closure(**base, verified=True, fitness=float('nan'), rmse_m=float('nan'), pose=None)
        target = self.db.scans[m]
        reg = icp(scan, target, yaw_pose(yaw), v['iterations'], v['max_corr_m'], v['inlier_m'],
                  cKDTree(target) if len(target) >= 3 else None)
        ok = reg.fitness >= v['min_fitness'] and reg.rmse_m <= v['max_rmse_m'] and \
            reg.translation_m <= v['max_translation_m']
        return Closure(**base, verified=bool(ok), fitness=reg.fitness, rmse_m=reg.rmse_m, pose=reg.pose)

    def _placed_match(self, c: Closure, query_pose: np.ndarray) -> Frame:
        """The matched frame as a learning sample: at the position the registration gives it relative to the
        query, in the query's odometry frame (odometry drift since the first visit does not move it away)."""
        rot, t = c.pose[:3, :3], c.pose[:3, 3]  # c.pose: (4, 4) match <- query, p_match = R p_query + t
        position = query_pose[:3, :3] @ (-rot.T @ t) + query_pose[:3, 3]  # match origin: -R^T t in query coords
        return Frame(index=self.first_id + c.match_id, image=self.db.images[c.match_id].copy(), position=position,
                     time=c.match_stamp, env=self.session)

    def _embed(self, model: torch.nn.Module, images: np.ndarray) -> np.ndarray:
        return embed_images(model, images, self.device, self.cfg['ocl']['eval_batch'],
                            precision=self.cfg['precision'], channels_last=self.cfg['channels_last'])

    def _publish(self) -> None:
        """The learner's weights become the query network's and the database is re-embedded with them; the
        bulk of the re-embedding runs outside the lock, so queries wait only for the frames added meanwhile."""
        state = {k: v.detach().clone() for k, v in self.method.model.state_dict().items()}
        self._staging.load_state_dict(state)
        n = self.db.size
        fresh = self._embed(self._staging, self.db.images[:n])
        with self._lock:
            self.query_model.load_state_dict(state)
            newer = self._embed(self.query_model, self.db.images[n:self.db.size])
            self.db.set_desc(np.concatenate([fresh, newer]))

    # ---- reports ----
    def latency(self) -> dict:
        """Per stage of add (and `query` = BEV + descriptor + search): p50 / p95 / max wall milliseconds per
        added scan; `track`: the same per scan given to track, when there were any (the last
        loop_closure.report_window scans of each)."""
        per = {}
        if len(self.timings):
            per = self._timing_columns()
            per['query'] = sum(per[s] for s in QUERY_STAGES)
        if len(self.track_s):
            per['track'] = self.track_s.column('seconds')
        return {s: {'p50_ms': 1e3 * float(np.percentile(v, 50)), 'p95_ms': 1e3 * float(np.percentile(v, 95)),
                    'max_ms': 1e3 * float(v.max())} for s, v in per.items()}

    def _timing_columns(self) -> dict:
        """Stage -> (scans in the window,) float64 wall seconds: the columns of `timings`."""
        rows = self.timings.rows()
        return {s: rows[:, i] for i, s in enumerate(STAGES)}

    def lag(self) -> dict:
        """How far learning is behind the stream: frames queued and age of the oldest queued frame at each add
        (background mode) and learning seconds per frame, over the last loop_closure.report_window of each;
        frames learned and skipped since the start."""
        if self.learner is None:
            return {}
        lr = self.learner
        behind = lr.lag.rows() if len(lr.lag) else np.zeros((1, 2))
        frames, seconds = behind[:, 0], behind[:, 1]
        learn = lr.learn_s.column('seconds') if len(lr.learn_s) else np.zeros(1)
        return {'mode': lr.mode, 'learned': lr.learned, 'skipped': lr.skipped, 'loop_pairs': lr.loop_pairs,
                'publishes': lr.publishes, 'steps': self.method.steps,
                'frames_behind_p95': float(np.percentile(frames, 95)), 'frames_behind_max': int(frames.max()),
                'seconds_behind_max': float(seconds.max()), 'learn_ms_per_frame_p50': 1e3 * float(np.median(learn)),
                'learn_ms_per_frame_mean': 1e3 * float(learn.mean())}

    # ---- persistence ----
    def drain(self) -> None:
        """Wait for the background learner to finish the frames it has queued."""
        if self.learner is not None:
            self.learner.drain()

    def close(self) -> None:
        """End the stream: the learner learns the pending partial stream batch and stops (after the frames it
        has queued), and the session ends as new_session ends it (the method's end_env: OCLPlace consolidates
        its LTM). add and track then refuse until new_session; so does a detector saved after close and loaded."""
        if self.learner is not None:
            self.learner.close()  # again after a load of a closed detector: stops the worker the load started
            if not self.closed:
                self.method.end_env(self.session)
        self.closed = True

    def save(self, path: str | Path) -> None:
        """Database, memories, both networks, optimiser, RNG, the last pose and stamp, the session's closures
        and the timings and lag so far, atomically in one file (the background learner finishes its queue
        first)."""
        self.drain()
        with self._lock:
            state = {'format': FORMAT, 'config': self.cfg, 'query_model': self.query_model.state_dict(),
                     'db': self.db.state_dict(), 'last_pose': self.last_pose, 'stamp': self._stamp,
                     'closed': self.closed, 'closures': _closures_state(self.closures),
                     'timings': self._timing_columns(),
                     'track_s': self.track_s.column('seconds'),
                     'session': [self.session, self.first_id], 'rng': self.rng.bit_generator.state,
                     'torch_rng': torch.get_rng_state(),
                     'odometry': self._odometry.state_dict() if self._odometry is not None else {},
                     'method': self.method.state_dict() if self.method is not None else {},
                     'learner': self.learner.state_dict() if self.learner is not None else {}}
        atomic_torch_save(Path(path), state)

    @classmethod
    def load(cls, path: str | Path) -> 'LoopDetector':
        """A detector saved by `save`, continuing where it stopped (KISS-ICP included: slam/odometry.py)."""
        sd = torch_load(path)
        if not isinstance(sd, dict) or sd.get('format') != FORMAT:
            raise CheckpointError(f'{path}: not a saved LoopDetector (format {FORMAT})')
        try:
            cfg = stored_config(sd['config'], str(path))  # keys added since the save take their defaults
        except ConfigError as e:
            raise CheckpointError(f'{path}: saved with settings this repository no longer has ({e})') from None
        detector = cls(cfg, sd['query_model'])
        detector.db.load_state_dict(numpy_tree(sd['db']))
        detector.last_pose = np.asarray(sd['last_pose'], dtype=np.float64)
        detector.session, detector.first_id = (int(v) for v in sd['session'])
        # files saved before these were kept: the stamp check falls back to the database's last stamp
        detector._stamp = None if sd.get('stamp') is None else float(sd['stamp'])
        detector.closed = bool(sd.get('closed', False))
        detector.closures = _closures_of(numpy_tree(sd['closures'])) if 'closures' in sd else []
        timings = numpy_tree(sd.get('timings', {}))
        if timings:  # stage -> column, as _timing_columns gives them
            detector.timings.load_state_dict({'columns': STAGES, 'rows': np.stack([timings[s] for s in STAGES], 1)},
                                             f'{path}: timings')
        detector.track_s.load_state_dict({'columns': ('seconds',), 'rows': numpy_tree(sd.get('track_s', []))},
                                         f'{path}: track_s')
        odometry = sd.get('odometry')
        if odometry or detector._odometry is not None:  # a file without KISS-ICP's state restarts at the last pose
            detector._odometry = detector._make_odometry(detector.last_pose)
        if odometry:  # KISS-ICP's pose, map and threshold: the same trajectory goes on
            detector._odometry.load_state_dict(numpy_tree(odometry))
        detector.rng.bit_generator.state = sd['rng']
        torch.set_rng_state(sd['torch_rng'])
        if detector.method is not None and sd['method']:
            detector.method.load_state_dict(sd['method'])
            detector.learner.load_state_dict(numpy_tree(sd['learner']))
        return detector


if __name__ == '__main__':  # a library: say so rather than exit silently
    print(__doc__.split('\n\n')[0] + '\n\nloop_closure.py is a library (LoopDetector); its demo on the synthetic world is '
          '`python slam_demo.py` (make slam-demo).')
