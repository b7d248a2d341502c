"""Wild-Places pose CSVs and quaternion <-> rotation matrix helpers (scipy's Rotation).

A pose CSV has one row per submap: a stamp, the position ``x, y, z`` (metres) and the
orientation quaternion ``qx, qy, qz, qw`` of world_T_submap. Two header conventions exist:
``%time,x,y,z,qx,qy,qz,qw`` (current releases, ``poses.csv``) and ``timestamp,x,...``
(older releases, ``poses_aligned.csv``). Columns are found by name, so extra columns and other
orders are fine; a file without a header row is read in that column order.

Stamps on disk are either float seconds (``1624335220.288548``) or int nanoseconds. Per file:
a stamp column where any value has a decimal point or an exponent is seconds; a column of plain
integers is nanoseconds when its largest magnitude is >= 1e11 (that many seconds is year 5138)
and seconds otherwise. Seconds are converted to nanoseconds exactly, decimal digit for digit
(never through a float64, which cannot hold an epoch time to the nanosecond).

:func:`write_poses_csv` writes the ``%time`` convention with the stamp as decimal seconds with
all nine fractional digits (``1624335220.288548000``): Wild-Places tools read it as float
seconds, and this reader gets the int nanoseconds back exactly.

Quaternions are in (x, y, z, w) order everywhere in this package.
"""

from __future__ import annotations

import os
from decimal import ROUND_HALF_EVEN, Decimal, InvalidOperation
from pathlib import Path

import numpy as np

from forestlpr_ros.errors import BadDataset
from forestlpr_ros.io.atomic import atomic_write_text
from forestlpr_ros.io.stamps import NS_PER_S

# Plain-integer stamps at or above this are nanoseconds; below it, seconds.
NS_DETECTION_THRESHOLD = 10**11
TIME_COLUMN_NAMES = ('time', 'timestamp', 'stamp', 't')
POSE_COLUMNS = ('x', 'y', 'z', 'qx', 'qy', 'qz', 'qw')
CSV_HEADER = '%time,x,y,z,qx,qy,qz,qw'


# --------------------------------------------------------------------------------------------
# Stamps


def _is_plain_integer(token: str) -> bool:
    return token.lstrip('+-').isdigit()


def seconds_text_to_ns(token: str) -> int:
    """Decimal seconds text (``'1624335220.288548'``, ``'1.5e3'``) -> int ns, exactly.

    More than nine fractional digits are rounded half to even. Raises ValueError on bad text.
    """
    try:
        value = Decimal(token.strip())
    except InvalidOperation:
        raise ValueError(f'stamp {token!r} is not a number') from None
    if not value.is_finite():
        raise ValueError(f'stamp {token!r} is not finite')
    return int((value * NS_PER_S).to_integral_value(rounding=ROUND_HALF_EVEN))


def parse_stamps_ns(tokens: list[str] | tuple[str, ...]) -> np.ndarray:
    """Stamp texts of one column -> (N,) int64 ns, with the seconds/ns detection above."""
    tokens = [token.strip() for token in tokens]
    if all(_is_plain_integer(token) for token in tokens):
        values = [int(token) for token in tokens]
        if values and max(abs(value) for value in values) >= NS_DETECTION_THRESHOLD:
            return np.array(values, dtype=np.int64)
        return np.array(values, dtype=np.int64) * NS_PER_S
    return np.array([seconds_text_to_ns(token) for token in tokens], dtype=np.int64)


def format_stamp_seconds(stamp_ns: int) -> str:
    """int ns -> decimal seconds text with nine fractional digits (exact, no float)."""
    stamp_ns = int(stamp_ns)
    sign = '-' if stamp_ns < 0 else ''
    seconds, nanoseconds = divmod(abs(stamp_ns), NS_PER_S)
    return f'{sign}{seconds}.{nanoseconds:09d}'


# --------------------------------------------------------------------------------------------
# Quaternions and poses


def quaternion_to_matrix(quaternions: np.ndarray) -> np.ndarray:
    """(..., 4) quaternions (x, y, z, w), any norm > 0 -> (..., 3, 3) float64 rotations."""
    from scipy.spatial.transform import Rotation

    q = np.asarray(quaternions, dtype=np.float64)
    if q.shape[-1:] != (4,):
        raise ValueError(f'quaternions must have shape (..., 4), got {q.shape!r}')
    norm = np.linalg.norm(q, axis=-1, keepdims=True)
    if np.any(~(norm > 1e-12)):
        raise ValueError('quaternion with zero (or non-finite) norm')
    flat = Rotation.from_quat(q.reshape(-1, 4)).as_matrix()
    return flat.reshape(q.shape[:-1] + (3, 3))


def matrix_to_quaternion(rotations: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotations -> (..., 4) unit quaternions (x, y, z, w) with w >= 0."""
    from scipy.spatial.transform import Rotation

    m = np.asarray(rotations, dtype=np.float64)
    if m.shape[-2:] != (3, 3):
        raise ValueError(f'rotations must have shape (..., 3, 3), got {m.shape!r}')
    q = Rotation.from_matrix(m.reshape(-1, 3, 3)).as_quat()
    q[q[:, 3] < 0] *= -1
    return q.reshape(m.shape[:-2] + (4,))


def pose_from_xyz_quat(positions: np.ndarray, quaternions: np.ndarray) -> np.ndarray:
    """(..., 3) positions and (..., 4) quaternions (x, y, z, w) -> (..., 4, 4) float64 poses."""
    positions = np.asarray(positions, dtype=np.float64)
    rotation = quaternion_to_matrix(quaternions)
    poses = np.zeros(rotation.shape[:-2] + (4, 4), dtype=np.float64)
    poses[..., :3, :3] = rotation
    poses[..., :3, 3] = positions
    poses[..., 3, 3] = 1.0
    return poses


def pose_to_xyz_quat(poses: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(..., 4, 4) poses -> ((..., 3) positions, (..., 4) quaternions (x, y, z, w), w >= 0)."""
    poses = np.asarray(poses, dtype=np.float64)
    if poses.shape[-2:] != (4, 4):
        raise ValueError(f'poses must have shape (..., 4, 4), got {poses.shape!r}')
    return poses[..., :3, 3].copy(), matrix_to_quaternion(poses[..., :3, :3])


# --------------------------------------------------------------------------------------------
# CSV files


def read_poses_csv(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray]:
    """Read a pose CSV -> (stamps_ns (N,) int64, poses (N, 4, 4) float64 world_T_submap).

    Rows stay in file order. Raises BadDataset for a missing file, missing columns, bad
    numbers, ragged rows or zero quaternions.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding='utf-8')
    except (OSError, UnicodeDecodeError) as err:
        raise BadDataset(f'cannot read pose file {str(path)!r}: {err}') from err
    lines = [line.strip() for line in text.splitlines()]
    lines = [line for line in lines if line]
    if not lines:
        raise BadDataset(f'pose file {str(path)!r} is empty')

    def split(line: str) -> list[str]:
        return [token.strip() for token in line.split(',')] if ',' in line else line.split()

    first = split(lines[0])
    if _looks_numeric(first[0]):
        names = ['time', *POSE_COLUMNS]
        rows = lines
    else:
        names = [name.lstrip('%#').strip().lower() for name in first]
        rows = lines[1:]
    time_column = next((names.index(n) for n in TIME_COLUMN_NAMES if n in names), None)
    missing = [column for column in POSE_COLUMNS if column not in names]
    if time_column is None or missing:
        wanted = missing + ([] if time_column is not None else ['%time or timestamp'])
        raise BadDataset(
            f'pose file {str(path)!r} lacks column(s) {wanted!r}; its header is {first!r}'
        )
    table = [split(line) for line in rows]
    for number, row in enumerate(table):
        if len(row) < len(names):
            raise BadDataset(
                f'pose file {str(path)!r} row {number + 1} has {len(row)} values, '
                f'expected {len(names)}: {rows[number]!r}'
            )
    try:
        stamps_ns = parse_stamps_ns([row[time_column] for row in table])
        columns = [names.index(column) for column in POSE_COLUMNS]
        values = np.array([[row[c] for c in columns] for row in table], dtype=str)
        values = values.reshape(len(table), len(POSE_COLUMNS)).astype(np.float64)
    except (ValueError, OverflowError) as err:
        raise BadDataset(f'pose file {str(path)!r} holds a bad number: {err}') from None
    if not np.isfinite(values).all():
        bad = int(np.flatnonzero(~np.isfinite(values).all(axis=1))[0])
        raise BadDataset(f'pose file {str(path)!r} row {bad + 1} is not finite: {rows[bad]!r}')
    norms = np.linalg.norm(values[:, 3:], axis=1)
    if np.any(norms < 1e-6):
        bad = int(np.flatnonzero(norms < 1e-6)[0])
        raise BadDataset(
            f'pose file {str(path)!r} row {bad + 1} has a zero quaternion: {rows[bad]!r}'
        )
    return stamps_ns, pose_from_xyz_quat(values[:, :3], values[:, 3:])


def write_poses_csv(path: str | os.PathLike, stamps_ns: np.ndarray, poses: np.ndarray) -> None:
    """Write ``%time,x,y,z,qx,qy,qz,qw`` atomically (stamps as exact decimal seconds).

    Positions and quaternions are written with 17 significant digits (float64 round trip);
    quaternions are unit with qw >= 0, so the matrices read back equal to ~1e-15.
    """
    stamps_ns = np.asarray(stamps_ns).reshape(-1)
    poses = np.asarray(poses, dtype=np.float64)
    if poses.shape != (stamps_ns.shape[0], 4, 4):
        raise BadDataset(
            f'poses must have shape ({stamps_ns.shape[0]}, 4, 4) to match the stamps, '
            f'got {poses.shape!r}'
        )
    positions, quaternions = pose_to_xyz_quat(poses)
    lines = [CSV_HEADER]
    for stamp, position, quaternion in zip(stamps_ns.tolist(), positions, quaternions):
        numbers = ','.join(f'{value:.17g}' for value in (*position, *quaternion))
        lines.append(f'{format_stamp_seconds(stamp)},{numbers}')
    atomic_write_text(path, '\n'.join(lines) + '\n')


def _looks_numeric(token: str) -> bool:
    try:
        float(token)
    except ValueError:
        return False
    return True
