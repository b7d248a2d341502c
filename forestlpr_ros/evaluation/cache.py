"""The evaluation's result cache: per-method outputs and peer results, keyed by content.

``<cache_dir>/<method>/<env>__<seq>__<key>.npy`` with a ``.json`` beside it, written
atomically. ``key`` hashes what the result depends on (the method's identity, the sequence's
identity and, for results of whole sequences, the protocol settings), so a changed input is a
miss, never a stale hit.
"""

from __future__ import annotations

import hashlib
import io
import json
import logging
import time
from pathlib import Path
from typing import Any

import numpy as np

from forestlpr_ros.io.atomic import atomic_open, atomic_write_text

logger = logging.getLogger(__name__)

CACHE_VERSION = 1


def _key(payload: Any) -> str:
    text = json.dumps(payload, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:20]


class ResultCache:
    """``.npy`` arrays with a ``.json`` description, keyed by content; ``root=None`` disables."""

    def __init__(self, root: str | Path | None) -> None:
        self.root = Path(root) if root is not None else None
        self.hits = 0
        self.misses = 0

    def _paths(self, method: str, label: str, key: str) -> tuple[Path, Path]:
        folder = self.root / method.replace(':', '_').replace('/', '_')
        stem = f'{label}__{key}'.replace('/', '_')
        return folder / f'{stem}.npy', folder / f'{stem}.json'

    def load(self, method: str, label: str, description: dict[str, Any]) -> np.ndarray | None:
        if self.root is None:
            return None
        key = _key(description)
        array_path, meta_path = self._paths(method, label, key)
        try:
            meta = json.loads(meta_path.read_text())
            if meta.get('key') != key or meta.get('version') != CACHE_VERSION:
                raise ValueError('stale')
            array = np.load(array_path, allow_pickle=False)
        except (OSError, ValueError) as err:
            if not isinstance(err, FileNotFoundError):
                logger.debug('cache miss for %s %s: %s', method, label, err)
            self.misses += 1
            return None
        self.hits += 1
        return array

    def save(
        self, method: str, label: str, description: dict[str, Any], array: np.ndarray
    ) -> None:
        if self.root is None:
            return
        key = _key(description)
        array_path, meta_path = self._paths(method, label, key)
        try:
            buffer = io.BytesIO()
            np.save(buffer, np.asarray(array), allow_pickle=False)
            with atomic_open(array_path) as handle:
                handle.write(buffer.getvalue())
            meta = {
                'version': CACHE_VERSION,
                'key': key,
                'method': method,
                'label': label,
                'shape': list(np.shape(array)),
                'dtype': str(np.asarray(array).dtype),
                'created': time.strftime('%Y-%m-%dT%H:%M:%S'),
                'description': description,
            }
            atomic_write_text(meta_path, json.dumps(meta, indent=1, default=str))
        except OSError as err:
            logger.warning('could not write the cache under %s: %s', self.root, err)


def default_cache_dir(dataset: str | Path, out_dir: str | Path) -> Path:
    """``<dataset>/.cache/forestlpr`` if writable, else ``<out>/.cache``."""
    preferred = Path(dataset) / '.cache' / 'forestlpr'
    try:
        preferred.mkdir(parents=True, exist_ok=True)
        probe = preferred / '.write_test'
        probe.write_bytes(b'')
        probe.unlink()
        return preferred
    except OSError:
        return Path(out_dir) / '.cache'


def sequence_label(sequence: Any) -> str:
    """A sequence's part of a cache file name: ``<env>__<seq>``."""
    return f'{sequence.env}__{sequence.name}'
