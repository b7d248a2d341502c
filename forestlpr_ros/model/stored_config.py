"""The configuration stored in a checkpoint, read without torch (for lpr_node to check its
parameters in a second instead of after torch and the model have loaded).

A checkpoint is a ``torch.save`` zip whose ``*/data.pkl`` holds the payload dict; its
``'config'`` entry is a JSON string (see forestlpr_ros.model.checkpoint). The pickle is
never unpickled here: ``pickletools.genops`` only walks its opcodes, and the string pushed
right after the key ``'config'`` is the JSON. Anything unexpected gives None, and
``load_checkpoint`` later reads the file for real and says what is wrong with it.
"""

from __future__ import annotations

import json
import os
import pickletools
import zipfile
from pathlib import Path

from forestlpr_ros.config import ForestLPRConfig, from_dict
from forestlpr_ros.errors import BadConfig

_STRINGS = {'BINUNICODE', 'SHORT_BINUNICODE', 'BINUNICODE8', 'UNICODE'}
_MEMO = {'BINPUT', 'LONG_BINPUT', 'MEMOIZE', 'PUT'}


def default_checkpoint_path() -> Path:
    """The shipped CPU model, ``forestlpr_ros/weights/forestlpr_cpu.pt`` (may not exist)."""
    return Path(__file__).resolve().parent.parent / 'weights' / 'forestlpr_cpu.pt'


def read_stored_config(path: str | os.PathLike) -> ForestLPRConfig | None:
    """The ForestLPRConfig a checkpoint was saved with, None when it cannot be read so."""
    try:
        with zipfile.ZipFile(path) as archive:
            names = [n for n in archive.namelist() if n.endswith('/data.pkl')]
            if len(names) != 1:
                return None
            data = archive.read(names[0])
        text = _string_after_key(data, 'config')
        if text is None:
            return None
        return from_dict(ForestLPRConfig, json.loads(text))
    except (OSError, zipfile.BadZipFile, ValueError, BadConfig):
        return None


def _string_after_key(data: bytes, key: str) -> str | None:
    after_key = False
    for opcode, argument, _ in pickletools.genops(data):
        if opcode.name in _MEMO:
            continue
        is_string = opcode.name in _STRINGS
        if after_key:
            return argument if is_string else None
        after_key = is_string and argument == key
    return None
