"""The place database on disk: snapshots written atomically, read back verified.

Layout of a database folder::

    dir/CURRENT              name of the complete snapshot, replaced atomically
    dir/snapshot-000007/     meta.json (format, version, dim, identity, count, runs,
                             size + sha256 of every file), stamps.npy, run_ids.npy,
                             pose_ids.npy, poses.npy, point_ids.npy, point_offsets.npy,
                             points.npy, index.faiss (faiss.serialize_index)

    dir/backup-000006/       an earlier snapshot kept on purpose (:func:`keep_backup`)

A snapshot is written into a temp folder (every file fsynced), renamed, and only then does
CURRENT switch to it; the previous snapshot is removed after the switch. A crash at any
moment leaves CURRENT naming a complete snapshot. Saving an empty database over a
non-empty snapshot first keeps that snapshot as a backup (hard links, no copy), and saves
never remove backups: an accidental reset cannot destroy a map. No pickle anywhere: arrays
are ``.npy`` read with ``allow_pickle=False``, the rest JSON and faiss' own format.
"""

from __future__ import annotations

import hashlib
import io
import json
import logging
import os
import re
import shutil
from pathlib import Path
from typing import Any

import faiss
import numpy as np

from forestlpr_ros.errors import BadDatabase
from forestlpr_ros.io.atomic import atomic_write_text, fsync_dir, temp_dir

logger = logging.getLogger(__name__)

FORMAT_NAME = 'forestlpr_place_db'
FORMAT_VERSION = 1
CURRENT_NAME = 'CURRENT'
SNAPSHOT_PREFIX = 'snapshot-'
BACKUP_PREFIX = 'backup-'
_SNAPSHOT_RE = re.compile(r'^snapshot-(\d{6,})$')
_BACKUP_RE = re.compile(r'^backup-(\d{6,})$')
#: The arrays of a snapshot, beside its ``index.faiss``.
ARRAY_FILES = (
    'stamps.npy',
    'run_ids.npy',
    'pose_ids.npy',
    'poses.npy',
    'point_ids.npy',
    'point_offsets.npy',
    'points.npy',
)
INDEX_FILE = 'index.faiss'


def write_snapshot(
    directory: str | os.PathLike,
    meta: dict[str, Any],
    arrays: dict[str, np.ndarray],
    index: faiss.Index,
) -> Path:
    """Write a new snapshot of ``arrays`` (:data:`ARRAY_FILES`) and ``index`` into
    ``directory`` atomically and make it current; returns its folder. ``meta``: the
    database's own fields (dim, identity, count, ...); the format, its version and every
    file's size and sha256 are added here."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    if int(meta['count']) == 0 and stored_count(directory):
        backup = keep_backup(directory)
        logger.warning('saving an empty database: the previous snapshot is kept as %s', backup)
    existing = _snapshot_numbers(directory)
    name = f'{SNAPSHOT_PREFIX}{(max(existing) + 1 if existing else 1):06d}'
    temp = temp_dir(directory, f'.{name}.')
    try:
        files = {
            name: _write_durable(temp / name, _npy_bytes(arrays[name])) for name in ARRAY_FILES
        }
        files[INDEX_FILE] = _write_durable(
            temp / INDEX_FILE, faiss.serialize_index(index).tobytes()
        )
        record = {'format': FORMAT_NAME, 'format_version': FORMAT_VERSION, **meta, 'files': files}
        _write_durable(temp / 'meta.json', json.dumps(record, indent=1).encode())
        fsync_dir(temp)
        final = directory / name
        os.replace(temp, final)
        fsync_dir(directory)
    except BaseException:
        shutil.rmtree(temp, ignore_errors=True)
        raise
    atomic_write_text(directory / CURRENT_NAME, name + '\n')
    # Remove older snapshots and what interrupted saves left (temp folders and files);
    # backups stay.
    for entry in directory.iterdir():
        if entry.name == name:
            continue
        if entry.is_dir() and (_SNAPSHOT_RE.match(entry.name) or _is_temp_folder(entry.name)):
            shutil.rmtree(entry, ignore_errors=True)
        elif entry.name.startswith(f'.{CURRENT_NAME}.') and entry.name.endswith('.tmp'):
            entry.unlink(missing_ok=True)
    return final


def read_snapshot(
    directory: str | os.PathLike, expected_identity: str | None = None
) -> tuple[Path, dict[str, Any], dict[str, np.ndarray], faiss.Index]:
    """(folder, meta, arrays by file name, index) of the current snapshot of ``directory``
    (or of a snapshot folder itself), every file checked against its recorded size and
    sha256. BadDatabase when it is missing, truncated, corrupt, of another format version,
    or built with another descriptor identity than ``expected_identity`` (when given)."""
    folder = _resolve_snapshot(Path(directory))
    meta = _read_meta(folder)
    if expected_identity is not None and meta['identity'] != expected_identity:
        raise BadDatabase(
            f'database {str(folder)!r} was built with descriptor identity '
            f'{meta["identity"]!r}, but this model has {expected_identity!r}; '
            'rebuild the database with this model'
        )
    blobs = {name: _read_verified(folder, name, info) for name, info in meta['files'].items()}
    for name in (*ARRAY_FILES, INDEX_FILE):
        if name not in blobs:
            raise BadDatabase(f'database {str(folder)!r} lacks {name!r}')
    arrays = {name: _npy_load(blobs[name], folder, name) for name in ARRAY_FILES}
    try:
        index = faiss.deserialize_index(np.frombuffer(blobs[INDEX_FILE], dtype=np.uint8))
    except RuntimeError as err:
        raise BadDatabase(f'database {str(folder)!r}: unreadable faiss index: {err}') from err
    return folder, meta, arrays, index


# ---------------------------------------------------------------------------------------------
# file helpers


def _npy_bytes(array: np.ndarray) -> bytes:
    buffer = io.BytesIO()
    np.save(buffer, np.ascontiguousarray(array), allow_pickle=False)
    return buffer.getvalue()


def _npy_load(data: bytes, folder: Path, name: str) -> np.ndarray:
    try:
        return np.load(io.BytesIO(data), allow_pickle=False)
    except (ValueError, OSError, EOFError) as err:
        raise BadDatabase(f'database {str(folder)!r}: unreadable {name!r}: {err}') from err


def _write_durable(path: Path, data: bytes) -> dict[str, int | str]:
    """Write ``data`` to ``path`` and fsync it; returns its size and sha256 for meta.json."""
    with open(path, 'wb') as handle:
        handle.write(data)
        handle.flush()
        os.fsync(handle.fileno())
    return {'bytes': len(data), 'sha256': hashlib.sha256(data).hexdigest()}


def _snapshot_numbers(directory: Path) -> list[int]:
    """Numbers of the snapshots and backups in ``directory`` (a new snapshot gets a larger one,
    so it never takes a backup's number)."""
    numbers = []
    for entry in directory.iterdir():
        match = _SNAPSHOT_RE.match(entry.name) or _BACKUP_RE.match(entry.name)
        if match and entry.is_dir():
            numbers.append(int(match.group(1)))
    return numbers


def _is_temp_folder(name: str) -> bool:
    return name.startswith((f'.{SNAPSHOT_PREFIX}', f'.{BACKUP_PREFIX}')) and name.endswith('.tmp')


def stored_count(directory: str | os.PathLike) -> int | None:
    """Entries in the current snapshot of ``directory`` (from its meta.json), None when there
    is no readable one."""
    try:
        return int(_read_meta(_resolve_snapshot(Path(directory)))['count'])
    except BadDatabase:
        return None


def backups(directory: str | os.PathLike) -> list[Path]:
    """The backup folders of ``directory``, oldest first."""
    directory = Path(directory)
    if not directory.is_dir():
        return []
    found = [entry for entry in directory.iterdir() if _BACKUP_RE.match(entry.name)]
    return sorted(found, key=lambda entry: int(entry.name[len(BACKUP_PREFIX) :]))


def keep_backup(directory: str | os.PathLike) -> Path | None:
    """Keep the current snapshot of ``directory`` as ``backup-<its number>``, which later saves
    never remove; returns that folder (None when there is no current snapshot).

    Snapshot files are never rewritten, so the backup holds hard links to them (a copy where
    links are not possible) and costs no space until the snapshot itself is removed. It is
    assembled in a temp folder and renamed, so it is complete or absent. A backup is a
    snapshot folder: ``PlaceDatabase.load(backup)`` reads it.
    """
    directory = Path(directory)
    try:
        folder = _resolve_snapshot(directory)
    except BadDatabase:
        return None
    match = _SNAPSHOT_RE.match(folder.name)
    if folder == directory or match is None:
        return None
    target = directory / f'{BACKUP_PREFIX}{match.group(1)}'
    if target.is_dir():
        return target
    temp = temp_dir(directory, f'.{target.name}.')
    try:
        for entry in folder.iterdir():
            if entry.is_file():
                try:
                    os.link(entry, temp / entry.name)
                except OSError:
                    shutil.copy2(entry, temp / entry.name)
        fsync_dir(temp)
        os.replace(temp, target)
        fsync_dir(directory)
    except BaseException:
        shutil.rmtree(temp, ignore_errors=True)
        raise
    logger.info('kept snapshot %s as %s', folder, target)
    return target


def _resolve_snapshot(directory: Path) -> Path:
    """The snapshot folder ``directory`` stands for: the one its CURRENT names, else itself
    when it is a snapshot folder (a backup, a copied snapshot)."""
    current = directory / CURRENT_NAME
    if not current.exists() and (directory / 'meta.json').is_file():
        return directory
    try:
        name = current.read_text().strip()
    except FileNotFoundError as err:
        raise BadDatabase(
            f'no place database in {str(directory)!r} (neither CURRENT nor meta.json)'
        ) from err
    except (OSError, UnicodeDecodeError) as err:
        raise BadDatabase(f'unreadable {str(current)!r}: {err}') from err
    if not _SNAPSHOT_RE.match(name):
        raise BadDatabase(f'{str(current)!r} names {name!r}, not a snapshot folder')
    folder = directory / name
    if not folder.is_dir():
        raise BadDatabase(f'{str(current)!r} names {name!r}, which does not exist')
    return folder


def _read_meta(folder: Path) -> dict:
    path = folder / 'meta.json'
    try:
        meta = json.loads(path.read_text())
    except FileNotFoundError as err:
        raise BadDatabase(f'database {str(folder)!r} has no meta.json') from err
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise BadDatabase(f'database {str(path)!r} is not valid JSON: {err}') from err
    if not isinstance(meta, dict) or meta.get('format') != FORMAT_NAME:
        raise BadDatabase(f'{str(path)!r} is not a {FORMAT_NAME} file')
    if meta.get('format_version') != FORMAT_VERSION:
        raise BadDatabase(
            f'database {str(folder)!r} has format version {meta.get("format_version")!r}; '
            f'this version reads {FORMAT_VERSION!r}'
        )
    for key, kind in (('dim', int), ('identity', str), ('count', int), ('files', dict)):
        if not isinstance(meta.get(key), kind):
            raise BadDatabase(f'database {str(path)!r}: missing or bad {key!r}')
    return meta


def _read_verified(folder: Path, name: str, info: object) -> bytes:
    """The bytes of ``folder/name``, checked against the size and sha256 meta.json recorded."""
    path = folder / name
    if '/' in name or name.startswith('.'):
        raise BadDatabase(f'database {str(folder)!r}: bad file name {name!r}')
    if not (
        isinstance(info, dict)
        and isinstance(info.get('bytes'), int)
        and isinstance(info.get('sha256'), str)
    ):
        raise BadDatabase(f'database {str(folder)!r}: bad file record for {name!r}: {info!r}')
    try:
        data = path.read_bytes()
    except FileNotFoundError as err:
        raise BadDatabase(f'database {str(folder)!r} lacks {name!r}') from err
    if len(data) != info['bytes']:
        raise BadDatabase(
            f'database file {str(path)!r} is truncated or padded: {len(data)} bytes, '
            f'expected {info["bytes"]!r}'
        )
    if hashlib.sha256(data).hexdigest() != info['sha256']:
        raise BadDatabase(f'database file {str(path)!r} is corrupt (sha256 mismatch)')
    return data
