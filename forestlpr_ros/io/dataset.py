"""Wild-Places style datasets on disk: discovery and loading of sequences.

Layout::

    <root>/<env>/<seq>/Clouds/<stamp>.pcd          (or Clouds_downsampled/, or .bin files)
    <root>/<env>/<seq>/poses_aligned.csv           (or poses.csv, or submap_poses.csv)

``root`` may be a folder of environments, one environment (a folder of sequences) or one
sequence. A folder is a sequence when it holds a clouds folder. Where several exist, the first
of :data:`CLOUD_FOLDERS` and of :data:`POSE_FILES` is used unless named explicitly
(``poses_aligned.csv`` first: its poses share one frame across the sequences of an
environment, which inter-sequence evaluation needs).

A cloud's file name is its stamp, int nanoseconds or float seconds (``1624335193.548962.pcd``;
same detection rule as the pose CSVs, see forestlpr_ros.io.poses). Each cloud is matched to the
pose row with the nearest stamp within a tolerance; clouds without one (and files whose names
are no stamps) are skipped with one warning per sequence.
"""

from __future__ import annotations

import hashlib
import logging
import os
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from forestlpr_ros.errors import BadDataset
from forestlpr_ros.io.bag import BagSubmap
from forestlpr_ros.io.kitti_bin import read_bin_xyz
from forestlpr_ros.io.pcd import read_pcd_xyz
from forestlpr_ros.io.poses import parse_stamps_ns, read_poses_csv
from forestlpr_ros.io.stamps import NS_PER_S, nearest_index

logger = logging.getLogger(__name__)

CLOUD_FOLDERS = ('Clouds', 'Clouds_downsampled')
POSE_FILES = ('poses_aligned.csv', 'poses.csv', 'submap_poses.csv')
CLOUD_SUFFIXES = ('.pcd', '.bin')
DEFAULT_TOLERANCE_S = 0.01


@dataclass(frozen=True)
class SequenceInfo:
    """Where one sequence lives: environment and sequence names, its folders and pose file."""

    env: str
    name: str
    path: Path
    clouds_dir: Path
    pose_path: Path


@dataclass(frozen=True, eq=False)
class Sequence:
    """A loaded sequence, in time order.

    ``stamps_ns`` (N,) int64 are the clouds' stamps; ``poses`` (N, 4, 4) float64
    world_T_submap (metres) of the matched pose rows; ``cloud_paths`` the N cloud files.
    ``skipped_clouds`` counts cloud files left out (no pose within the tolerance, no stamp in
    the name, or a repeated stamp).
    """

    info: SequenceInfo
    stamps_ns: np.ndarray
    poses: np.ndarray
    cloud_paths: tuple[Path, ...]
    skipped_clouds: int = 0

    @property
    def env(self) -> str:
        return self.info.env

    @property
    def name(self) -> str:
        return self.info.name

    @property
    def positions(self) -> np.ndarray:
        """(N, 3) float64 submap positions in the world frame (metres)."""
        return self.poses[:, :3, 3]

    def __len__(self) -> int:
        return len(self.cloud_paths)

    def load_points(self, index: int) -> np.ndarray:
        """Cloud ``index`` -> (M, 3) float32 x, y, z in the submap frame, finite points only."""
        return load_cloud_xyz(self.cloud_paths[index])

    def submaps(self) -> Iterator[BagSubmap]:
        """Iterate (stamp_ns, points, pose) records, as read_bag_submaps does for a bag."""
        for index in range(len(self)):
            yield BagSubmap(
                int(self.stamps_ns[index]), self.load_points(index), self.poses[index].copy()
            )


def load_cloud_xyz(path: str | os.PathLike) -> np.ndarray:
    """A .pcd or .bin cloud -> (M, 3) float32 x, y, z, finite points only."""
    path = Path(path)
    if path.suffix.lower() == '.bin':
        return read_bin_xyz(path)
    return read_pcd_xyz(path)


def _clouds_dir(folder: Path, clouds_folder: str | None) -> Path | None:
    names = (clouds_folder,) if clouds_folder else CLOUD_FOLDERS
    return next((folder / name for name in names if (folder / name).is_dir()), None)


def _subfolders(folder: Path) -> list[Path]:
    return sorted(
        child for child in folder.iterdir() if child.is_dir() and not child.name.startswith('.')
    )


def find_sequences(
    root: str | os.PathLike,
    *,
    clouds_folder: str | None = None,
    pose_file: str | None = None,
) -> list[SequenceInfo]:
    """Find the sequences under ``root`` (envs folder, one env, or one sequence), sorted.

    ``clouds_folder`` / ``pose_file`` force a folder / file name instead of the defaults'
    order. Raises BadDataset when ``root`` is missing, holds no sequence, or a sequence has no
    pose file.
    """
    root = Path(root)
    if not root.is_dir():
        raise BadDataset(f'dataset root {str(root)!r} is not a folder')
    if _clouds_dir(root, clouds_folder) is not None:
        candidates = [(root.parent.name or root.name, root)]
    else:
        candidates = [
            (root.name, child)
            for child in _subfolders(root)
            if _clouds_dir(child, clouds_folder) is not None
        ]
        if not candidates:
            candidates = [
                (env.name, child)
                for env in _subfolders(root)
                for child in _subfolders(env)
                if _clouds_dir(child, clouds_folder) is not None
            ]
    if not candidates:
        wanted = clouds_folder or ' or '.join(CLOUD_FOLDERS)
        raise BadDataset(
            f'no sequences under {str(root)!r}: expected <root>/<env>/<seq>/{wanted}/, '
            f'<env>/<seq>/{wanted}/ or <seq>/{wanted}/'
        )
    sequences = []
    pose_names = (pose_file,) if pose_file else POSE_FILES
    for env, folder in candidates:
        pose_path = next((folder / n for n in pose_names if (folder / n).is_file()), None)
        if pose_path is None:
            raise BadDataset(
                f'sequence {str(folder)!r} has no pose file (looked for {list(pose_names)!r})'
            )
        clouds_dir = _clouds_dir(folder, clouds_folder)
        sequences.append(SequenceInfo(env, folder.name, folder, clouds_dir, pose_path))
    return sequences


def _cloud_stamp_ns(path: Path) -> int | None:
    try:
        return int(parse_stamps_ns([path.stem])[0])
    except (ValueError, OverflowError):
        return None


def load_sequence(info: SequenceInfo, *, tolerance_s: float = DEFAULT_TOLERANCE_S) -> Sequence:
    """Read the pose file and list the clouds of ``info``; match clouds to poses.

    Clouds are not read here (see Sequence.load_points). Raises BadDataset for a bad pose file,
    a missing clouds folder or a sequence where no cloud matches a pose.
    """
    pose_stamps, poses = read_poses_csv(info.pose_path)
    order = np.argsort(pose_stamps, kind='stable')
    pose_stamps, poses = pose_stamps[order], poses[order]
    try:
        files = [
            path
            for path in info.clouds_dir.iterdir()
            if path.suffix.lower() in CLOUD_SUFFIXES and path.is_file()
        ]
    except OSError as err:
        raise BadDataset(f'cannot list clouds folder {str(info.clouds_dir)!r}: {err}') from err

    stamped = []
    unnamed = 0
    for path in files:
        stamp = _cloud_stamp_ns(path)
        if stamp is None:
            unnamed += 1
        else:
            stamped.append((stamp, path))
    stamped.sort()
    tolerance_ns = int(round(tolerance_s * NS_PER_S))
    stamps, matched, paths = [], [], []
    unmatched = repeated = 0
    for stamp, path in stamped:
        if stamps and stamp == stamps[-1]:
            repeated += 1
            continue
        best = nearest_index(pose_stamps, stamp, tolerance_ns)
        if best is None:
            unmatched += 1
            continue
        stamps.append(stamp)
        matched.append(best)
        paths.append(path)

    skipped = unnamed + unmatched + repeated
    if skipped:
        logger.warning(
            '%s/%s: skipped %d of %d cloud files (%d without a pose within %.3f s, '
            '%d without a stamp in the name, %d repeated stamps)',
            info.env,
            info.name,
            skipped,
            len(files),
            unmatched,
            tolerance_s,
            unnamed,
            repeated,
        )
    if not paths:
        raise BadDataset(
            f'sequence {str(info.path)!r}: none of its {len(files)} cloud files in '
            f'{str(info.clouds_dir)!r} matches a pose of {str(info.pose_path)!r} '
            f'within {tolerance_s} s'
        )
    return Sequence(
        info=info,
        stamps_ns=np.asarray(stamps, dtype=np.int64),
        poses=poses[np.asarray(matched, dtype=np.int64)],
        cloud_paths=tuple(paths),
        skipped_clouds=skipped,
    )


def sequence_identity(sequence: Sequence) -> dict:
    """What anything computed from a sequence depends on: its names, stamps and cloud files
    (name, size, mtime). Worlds of one preset share environment and sequence names and often
    their stamps; their files tell them apart. The key of the evaluation and training caches."""
    files = hashlib.sha256()
    for path in sequence.cloud_paths:
        stat = Path(path).stat()
        files.update(f'{Path(path).name}:{stat.st_size}:{stat.st_mtime_ns};'.encode())
    stamps = np.ascontiguousarray(sequence.stamps_ns, dtype=np.int64)
    return {
        'env': sequence.env,
        'name': sequence.name,
        'num_submaps': int(stamps.size),
        'stamps_sha256': hashlib.sha256(stamps.tobytes()).hexdigest(),
        'files_sha256': files.hexdigest(),
    }
