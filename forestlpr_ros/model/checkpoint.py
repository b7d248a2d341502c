"""Model checkpoints: one file with the configuration, the weights and training metadata.

Layout (a ``torch.save`` zip, read back with ``torch.load(weights_only=True)``; no pickled
objects beyond plain containers, strings and tensors)::

    {'format': 'forestlpr-checkpoint', 'version': 1,
     'config': JSON of to_dict(ForestLPRConfig)   # the whole configuration it was made with
     'metadata': JSON of a plain dict             # data, steps, metrics, ...
     'state_dict': {name: tensor},                # ForestLPR's state dict, on CPU
     'weights_digest': sha256 prefix of the state dict}

Configuration and metadata are stored as JSON text so that whatever a caller puts in them
stays loadable with ``weights_only=True``. The digest is recomputed on load: it catches a
damaged tensor that the zip container itself does not notice, and it names the weights in
:func:`descriptor_identity` (a place database stores the identity of the descriptors in it).

Only the sections the descriptor depends on (``preprocess``, ``bev``, ``model``) must match
an expected configuration; thresholds, database and node settings may differ freely.
"""

from __future__ import annotations

import hashlib
import itertools
import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from torch import nn

from forestlpr_ros.config import ForestLPRConfig, config_hash, flatten, from_dict, to_dict
from forestlpr_ros.errors import BadCheckpoint, BadConfig
from forestlpr_ros.io.atomic import atomic_open
from forestlpr_ros.model.network import ForestLPR
from forestlpr_ros.model.stored_config import default_checkpoint_path  # noqa: F401 (re-export)
from forestlpr_ros.model.timm_compat import import_timm

FORMAT = 'forestlpr-checkpoint'
VERSION = 1
DESCRIPTOR_SECTIONS = ('preprocess', 'bev', 'model')
DIGEST_CHARS = 16
#: Model settings added after databases were saved, left out of the descriptor identity while
#: at these values (where the descriptor is what it was before they existed).
LATER_MODEL_SETTINGS: dict[str, Any] = {
    'heading_shifts': [],
    'heading_centre': True,
    'ring_spectrum': 0.0,
    'ring_spectrum_harmonics': 6,
    'ring_spectrum_dim': 0,
    'ring_spectrum_reduce': False,
    'side_view': 0.0,
    'side_view_blank_deg': 120.0,
    'side_view_dim': 0,
    'side_view_copies': True,
    'side_view_tokens': False,
}


def weights_digest(weights: nn.Module | dict[str, torch.Tensor]) -> str:
    """A short sha256 over names, dtypes, shapes and bytes of a state dict (sorted by name)."""
    state = weights.state_dict() if isinstance(weights, nn.Module) else weights
    digest = hashlib.sha256()
    for name in sorted(state):
        tensor = state[name].detach().cpu().contiguous()
        digest.update(f'{name}|{tensor.dtype}|{tuple(tensor.shape)}|'.encode())
        digest.update(
            tensor.reshape(-1).view(torch.uint8).numpy().tobytes() if tensor.numel() else b''
        )
    return digest.hexdigest()[:DIGEST_CHARS]


def descriptor_identity(
    config: ForestLPRConfig, weights: str | nn.Module | dict[str, torch.Tensor] | None = None
) -> str:
    """Identity of the descriptors a (config, weights) pair produces: ``'<cfg>-<weights>'``.

    ``<cfg>`` is ``config_hash`` of the preprocess, bev and model sections (without the
    ``LATER_MODEL_SETTINGS`` at their neutral values, so saved maps keep loading); ``<weights>`` is
    :func:`weights_digest` (``weights`` may be the digest itself, a model or a state dict);
    without weights the identity is ``'<cfg>'`` alone.
    """
    plain = {name: to_dict(getattr(config, name)) for name in DESCRIPTOR_SECTIONS}
    for key, neutral in LATER_MODEL_SETTINGS.items():
        if plain['model'].get(key) == neutral:
            del plain['model'][key]
    sections = config_hash(*(plain[name] for name in DESCRIPTOR_SECTIONS))
    if weights is None:
        return sections
    digest = weights if isinstance(weights, str) else weights_digest(weights)
    return f'{sections}-{digest}'


@dataclass
class LoadedCheckpoint:
    """A model restored from a checkpoint, in eval mode, with its configuration."""

    model: ForestLPR
    config: ForestLPRConfig
    metadata: dict[str, Any] = field(default_factory=dict)
    weights_digest: str = ''
    path: Path | None = None

    @property
    def identity(self) -> str:
        return descriptor_identity(self.config, self.weights_digest)


def save_checkpoint(
    path: str | os.PathLike,
    model: ForestLPR,
    config: ForestLPRConfig,
    metadata: dict[str, Any] | None = None,
) -> str:
    """Write ``model`` with ``config`` and JSON-serialisable ``metadata`` atomically.

    ``config.model`` and ``config.bev.num_slices`` must be what ``model`` was built with.
    Returns the weights digest.
    """
    if model.config != config.model:
        raise BadConfig(
            f'model was built with {to_dict(model.config)!r}, config.model is '
            f'{to_dict(config.model)!r}'
        )
    if model.num_slices != config.bev.num_slices:
        raise BadConfig(
            f'model takes {model.num_slices!r} slices, config.bev.num_slices is '
            f'{config.bev.num_slices!r}'
        )
    try:
        metadata_json = json.dumps(metadata or {}, sort_keys=True)
    except (TypeError, ValueError) as err:
        raise BadCheckpoint(f'checkpoint metadata must be JSON-serialisable: {err}') from err
    state = {name: tensor.detach().cpu().clone() for name, tensor in model.state_dict().items()}
    digest = weights_digest(state)
    payload = {
        'format': FORMAT,
        'version': VERSION,
        'config': json.dumps(to_dict(config), sort_keys=True),
        'metadata': metadata_json,
        'state_dict': state,
        'weights_digest': digest,
    }
    with atomic_open(path) as handle:
        torch.save(payload, handle)
    return digest


def config_differences(stored: ForestLPRConfig, expected: ForestLPRConfig) -> list[str]:
    """``'key: stored != expected'`` for each descriptor-relevant key that differs."""
    ours, theirs = flatten(stored), flatten(expected)
    differences = []
    for key in sorted(set(ours) | set(theirs)):
        if key.split('.', 1)[0] in DESCRIPTOR_SECTIONS and ours.get(key) != theirs.get(key):
            differences.append(
                f'{key}: checkpoint {ours.get(key)!r} != expected {theirs.get(key)!r}'
            )
    return differences


def _read_payload(path: Path) -> dict[str, Any]:
    if not path.is_file():
        raise BadCheckpoint(f'checkpoint not found: {str(path)!r}')
    try:
        payload = torch.load(path, map_location='cpu', weights_only=True)
    except Exception as err:  # torch raises several kinds (zip, pickle, EOF, runtime)
        raise BadCheckpoint(
            f'checkpoint {str(path)!r} is truncated or corrupt: {type(err).__name__}: {err}'
        ) from err
    if not isinstance(payload, dict) or payload.get('format') != FORMAT:
        got = payload.get('format') if isinstance(payload, dict) else type(payload).__name__
        raise BadCheckpoint(
            f'{str(path)!r} is not a ForestLPR checkpoint (format {got!r}, expected {FORMAT!r})'
        )
    if payload.get('version') != VERSION:
        raise BadCheckpoint(
            f'checkpoint {str(path)!r} has format version {payload.get("version")!r}, '
            f'this code reads version {VERSION!r}'
        )
    missing = [
        k for k in ('config', 'metadata', 'state_dict', 'weights_digest') if k not in payload
    ]
    if missing:
        raise BadCheckpoint(f'checkpoint {str(path)!r} lacks the entries {missing!r}')
    return payload


def load_checkpoint(
    path: str | os.PathLike, expected: ForestLPRConfig | None = None
) -> LoadedCheckpoint:
    """Restore a checkpoint written by :func:`save_checkpoint` (model in eval mode, on CPU).

    With ``expected``, its preprocess / bev / model sections must equal the stored ones
    (else :class:`BadCheckpoint` listing every difference) and the returned ``config`` is
    ``expected`` (so that the caller's other settings apply); otherwise it is the stored one.
    """
    path = Path(path)
    payload = _read_payload(path)
    try:
        stored = from_dict(ForestLPRConfig, json.loads(payload['config']))
        metadata = json.loads(payload['metadata'])
    except (BadConfig, TypeError, ValueError) as err:
        raise BadCheckpoint(
            f'checkpoint {str(path)!r} has an unreadable configuration: {err}'
        ) from err
    state = payload['state_dict']
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise BadCheckpoint(f'checkpoint {str(path)!r} has no valid state dict')
    digest = weights_digest(state)
    if digest != payload['weights_digest']:
        raise BadCheckpoint(
            f'checkpoint {str(path)!r} is corrupt: weights digest {digest!r} != stored '
            f'{payload["weights_digest"]!r}'
        )
    if expected is not None:
        differences = config_differences(stored, expected)
        if differences:
            raise BadCheckpoint(
                f'checkpoint {str(path)!r} does not match the configuration: '
                + '; '.join(differences)
            )
    model = _model_holding(stored, state, source=str(path))
    model.eval()
    return LoadedCheckpoint(
        model=model,
        config=expected if expected is not None else stored,
        metadata=metadata,
        weights_digest=digest,
        path=path,
    )


def _model_holding(
    config: ForestLPRConfig, state: dict[str, torch.Tensor], source: str
) -> ForestLPR:
    """The network with the tensors of ``state``.

    It is built on the meta device and handed the checkpoint's tensors, skipping the random
    initialisation that loading would overwrite at once (1-2.5 s of lpr_node's start on a
    shared 2-core machine). Where that would leave a tensor unset or change a dtype, it is
    built and loaded the ordinary way.
    """
    import_timm()  # before the meta device: tensors made at timm's import must be real
    with torch.device('meta'):
        skeleton = ForestLPR(config.model, config.bev.num_slices)
    own = skeleton.state_dict()
    if all(name not in own or own[name].dtype == value.dtype for name, value in state.items()):
        load_exact_state_dict(skeleton, state, source=source, assign=True)
        tensors = itertools.chain(skeleton.parameters(), skeleton.buffers())
        if not any(tensor.is_meta for tensor in tensors):
            return skeleton
    model = ForestLPR(config.model, config.bev.num_slices)
    load_exact_state_dict(model, state, source=source)
    return model


def load_exact_state_dict(
    model: nn.Module, state: dict[str, torch.Tensor], source: str, *, assign: bool = False
) -> None:
    """``load_state_dict(strict=True)`` whose failure names missing, unexpected, reshaped keys;
    ``assign``: the model takes the tensors themselves (see ``nn.Module.load_state_dict``)."""
    own = model.state_dict()
    missing = sorted(set(own) - set(state))
    unexpected = sorted(set(state) - set(own))
    reshaped = [
        f'{name} {tuple(state[name].shape)} != {tuple(own[name].shape)}'
        for name in sorted(set(own) & set(state))
        if state[name].shape != own[name].shape
    ]
    if missing or unexpected or reshaped:
        raise BadCheckpoint(
            f'state dict of {source!r} does not fit the model: missing {missing[:8]!r}, '
            f'unexpected {unexpected[:8]!r}, shape mismatch {reshaped[:8]!r}'
        )
    model.load_state_dict(state, strict=True, assign=assign)


def copy_matching_weights(
    target: nn.Module, source: nn.Module | dict[str, torch.Tensor]
) -> list[str]:
    """Copy every tensor whose name and shape match (e.g. stage-1 ``single`` -> ``paper``).

    Returns the names of the target's tensors that were *not* copied.
    """
    state = source.state_dict() if isinstance(source, nn.Module) else source
    own = target.state_dict()
    matching = {k: v for k, v in state.items() if k in own and v.shape == own[k].shape}
    target.load_state_dict(matching, strict=False)
    return sorted(set(own) - set(matching))
