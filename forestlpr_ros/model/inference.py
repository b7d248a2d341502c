"""Fast CPU descriptor extraction and the rotation check of a descriptor.

:class:`DescriptorExtractor` runs a :class:`ForestLPR` under ``torch.inference_mode`` with
one thread per core, on the fastest *correct* path of the CPU it runs on, chosen at
construction by measurement:

``fp32``      the model as trained (the peer every other path is checked against);
``bf16``      the transformer trunk in bfloat16, the pooling and spectrum head after it in
              fp32 (the head's sums and whitening in bf16 cost cosine: 0.953 for the
              shipped six-pass weights, 0.9996 with the head in fp32), attention as
              explicit products and GeM by exp and log (:func:`_faster_kernels`); tried
              only where oneDNN reports native bf16 (AMX or AVX512-BF16): there it is the
              fastest path, elsewhere ~2x *slower* than fp32;
``int8``      dynamic int8 quantisation (per-channel weights) of the transformer blocks'
              qkv and MLP Linear layers (:func:`int8_layers`), activations quantised per
              call, after their input range was moved into the weights
              (:func:`smooth_activations`); the attention output projection and the head
              stay fp32 (quantising those costs cosine);
``int8_mlp``  the same for the MLP layers only (more accurate, less fast; tried only
              where ``int8`` falls below ``MIN_COSINE``);
``<path>_frozen``  fp32, bf16 or int8 traced and frozen by TorchScript for the node's
              input shape (batch 1; other shapes run the eager twin): the weights folded
              into the graph and no Python dispatch per module (:class:`FrozenForShape`).

``precision='auto'`` builds every candidate, keeps those whose descriptors of probe inputs
have cosine >= ``MIN_COSINE`` to fp32, times them interleaved (``PATH_RUNS`` runs after a
warm-up) and keeps the fastest; fp32 is always a candidate, so the path is never slower
than fp32 on the machine at hand. ``.paths_ms`` holds what was measured, ``.precision`` the
choice. A fixed precision skips the measurement.

Measured on the 2-core development machine (``Intel(R) Xeon(R) Processor`` with AMX; cpu
preset, batch 1, 2 threads, other jobs stopped, ``forestlpr bench model --json``): with
native bf16, bf16_frozen 27 ms against fp32 eager 61 ms; with oneDNN limited to AVX512-VNNI
(``ONEDNN_MAX_CPU_ISA=AVX512_CORE_VNNI``, a CPU without bf16), int8_frozen 42-50 ms
against fp32 eager 66-82 ms (1.6x; cosine 0.9999 on the probes), eager int8 44-62 ms.
Quantising the attention projection too costs cosine (0.9987, refused). On an ``AMD EPYC``
(Zen 3: AVX2, no AVX-512, no native bf16; the shipped 3-pass weights, 2 threads) the int8
path's probe cosine was 0.99877 with every qkv and MLP layer quantised as they were
(refused), 0.99914 after the smoothing, 0.99954 with the first half's fc2 left in fp32 (the
path now); int8_frozen 15.5 / 17.5 ms against fp32 eager 20.9 / 22.3 ms (two runs of the
benchmark). Tried and not kept:
``torch.compile`` (34 s compile for no gain), ONNX Runtime (a large extra dependency), the
oneDNN quantised engine (no faster than fbgemm without AMX).

Threads: one per core is fastest on an idle machine, but OpenMP's barriers make it fragile
when another process keeps the cores busy; pass ``threads=1`` where that is the norm.
"""

from __future__ import annotations

import copy
import ctypes
import logging
import math
import statistics
import time
from collections.abc import Callable, Sequence

import numpy as np
import torch
import torch.nn.functional as F

from forestlpr_ros.config import ForestLPRConfig
from forestlpr_ros.errors import BadConfig, BadPointCloud
from forestlpr_ros.model.inference_paths import FROZEN, PATHS, Precision
from forestlpr_ros.model.network import ForestLPR, GeM
from forestlpr_ros.threads import available_cores

LOGGER = logging.getLogger(__name__)
MIN_COSINE = 0.999
#: Timed runs per candidate path when ``precision='auto'`` (after one warm-up run each).
PATH_RUNS = 3


def native_bf16() -> bool:
    """True where the CPU runs bfloat16 matmuls in hardware (AVX512-BF16 or AMX).

    Not oneDNN's ``_is_mkldnn_bf16_supported``: that is true on every AVX-512 CPU, where
    oneDNN emulates bf16 (a Skylake Xeon without AVX512-BF16 ran the bf16 model 2x slower
    than fp32).
    """
    try:
        if not torch.backends.mkldnn.is_available():
            return False
        return bool(torch.cpu._is_avx512_bf16_supported() or torch.cpu._is_amx_tile_supported())
    except (AttributeError, RuntimeError):
        return False


def synthetic_slices(
    num_slices: int, grid: int, seed: int = 0, density: float = 0.05
) -> np.ndarray:
    """A sparse BEV-like stack ``(S, G, G)`` float32 in [0, 1]: random occupied cells.

    Content does not change the speed of the network; used for probes and benchmarks.
    """
    rng = np.random.default_rng(seed)
    occupied = rng.random((num_slices, grid, grid)) < density
    return (occupied * rng.random((num_slices, grid, grid))).astype(np.float32)


class DescriptorExtractor:
    """BEV slices -> descriptors on the CPU, fast path chosen once at construction.

    ``describe(slices (S, G, G))`` -> ``(D,)`` float32 unit norm; ``describe_batch`` takes a
    sequence or array ``(B, S, G, G)`` and returns ``(B, D)``. Input is float in [0, 1]
    (``bev_slices``' output); any ``G`` is resized to the model's input size.

    ``threads``: ``torch.set_num_threads`` for the process (default: all available cores).
    ``precision``: ``'auto'`` (measure, see the module docstring) or one of ``PATHS``; the
    path used is ``.precision``. Only the chosen path's model is kept (``.model``): callers
    that drop their own reference to the fp32 model free its memory.
    """

    def __init__(
        self,
        model: ForestLPR,
        config: ForestLPRConfig,
        *,
        precision: Precision = 'auto',
        threads: int | None = None,
        batch_size: int = 8,
    ) -> None:
        if precision not in ('auto', *PATHS):
            raise BadConfig(f'precision must be auto or one of {PATHS}, got {precision!r}')
        if model.num_slices != config.bev.num_slices:
            raise BadConfig(
                f'model takes {model.num_slices!r} slices, config.bev.num_slices is '
                f'{config.bev.num_slices!r}'
            )
        self.config = config
        self.num_slices = config.bev.num_slices
        self.dim = model.output_dim
        self.batch_size = max(1, int(batch_size))
        self.threads = threads or available_cores()
        torch.set_num_threads(self.threads)
        model.eval()
        #: Median ms per submap of every path timed at construction ('auto' only).
        self.paths_ms: dict[str, float] = {}
        #: Cosine to fp32 of every path built, on the probe inputs (worst probe).
        self.path_cosines: dict[str, float] = {'fp32': 1.0}
        if precision == 'auto':
            self.precision, self.model = self._fastest_path(model)
        else:
            self.precision = precision
            self.model = (
                model
                if precision == 'fp32'
                else build_path(model, precision, grid=config.bev.grid_cells)
            )
        self.probe_cosine = self.path_cosines.get(self.precision, 1.0)
        release_free_memory()

    def _probes(self) -> torch.Tensor:
        grid = self.config.bev.grid_cells
        return torch.from_numpy(
            np.stack([synthetic_slices(self.num_slices, grid, seed=s) for s in range(3)])
        )

    def _fastest_path(self, model: ForestLPR) -> tuple[str, torch.nn.Module]:
        """Build the candidates, drop the inaccurate ones, time the rest, keep the fastest."""
        probes = self._probes()
        with torch.inference_mode():
            reference = model(probes)
        candidates: dict[str, torch.nn.Module] = {'fp32': model}
        for path in PATHS[1:]:
            eager = path.removesuffix(FROZEN)
            if eager == 'bf16' and not native_bf16():
                continue
            if path == 'int8_mlp' and 'int8' in candidates:  # fewer int8 layers: slower
                continue
            if path.endswith(FROZEN):
                if eager not in candidates:  # the same numerics: refused already
                    continue
                built = FrozenForShape(candidates[eager], probes[:1])
            else:
                built = build_path(model, path)
            with torch.inference_mode():  # one probe per call: the path the node runs
                outputs = torch.cat([run_path(built, path, probe[None]) for probe in probes])
            cosine = float(F.cosine_similarity(outputs, reference, dim=-1).min())
            self.path_cosines[path] = round(cosine, 6)
            if cosine >= MIN_COSINE:
                candidates[path] = built
            else:
                LOGGER.info('%s path cosine %.5f < %.3f: not used', path, cosine, MIN_COSINE)
        single = probes[:1]
        times: dict[str, list[float]] = {path: [] for path in candidates}
        with torch.inference_mode():
            for path, built in candidates.items():
                run_path(built, path, single)  # warm-up: first-call allocations, kernels
            for _ in range(PATH_RUNS):
                for path, built in candidates.items():
                    start = time.perf_counter()
                    run_path(built, path, single)
                    times[path].append((time.perf_counter() - start) * 1e3)
        self.paths_ms = {path: round(statistics.median(t), 2) for path, t in times.items()}
        best = min(self.paths_ms, key=self.paths_ms.get)
        return best, candidates[best]

    def _run(self, slices: torch.Tensor) -> torch.Tensor:
        return run_path(self.model, self.precision, slices)

    def _as_tensor(self, slices: np.ndarray | torch.Tensor) -> torch.Tensor:
        tensor = torch.as_tensor(np.asarray(slices, dtype=np.float32))
        if tensor.ndim != 4 or tensor.shape[1] != self.num_slices:
            raise BadConfig(
                f'expected slices (B, {self.num_slices}, G, G), got shape {tuple(tensor.shape)!r}'
            )
        if not torch.isfinite(tensor).all():
            raise BadPointCloud('BEV slices contain NaN or infinite values')
        return tensor

    def describe_batch(self, slices: Sequence[np.ndarray] | np.ndarray) -> np.ndarray:
        """``(B, S, G, G)`` -> ``(B, D)`` float32, unit L2 norm per row."""
        if isinstance(slices, (list, tuple)):
            if not slices:
                return np.zeros((0, self.dim), np.float32)
            slices = np.stack([np.asarray(s, dtype=np.float32) for s in slices])
        tensor = self._as_tensor(slices)
        outputs = []
        with torch.inference_mode():
            for start in range(0, tensor.shape[0], self.batch_size):
                chunk = tensor[start : start + self.batch_size]
                outputs.append(self._run(chunk))
        if not outputs:
            return np.zeros((0, self.dim), np.float32)
        return torch.cat(outputs).numpy().astype(np.float32, copy=False)

    def describe(self, slices: np.ndarray) -> np.ndarray:
        """``(S, G, G)`` -> ``(D,)`` float32, unit L2 norm."""
        array = np.asarray(slices, dtype=np.float32)
        if array.ndim != 3:
            raise BadConfig(f'expected slices (S, G, G), got shape {array.shape!r}')
        return self.describe_batch(array[None])[0]


class FrozenForShape(torch.nn.Module):
    """``eager`` traced and frozen with TorchScript for the one input shape of ``example``
    (batch 1: the node's); any other shape runs ``eager``.

    Freezing folds the weights into the graph and drops the Python dispatch of ~300 small
    modules per call; it pays most on the int8 path (measured on the 2-core Xeon with
    oneDNN limited to AVX512-VNNI, i.e. no bf16: int8 55 -> 38 ms, fp32 62 -> 56 ms).
    """

    def __init__(self, eager: torch.nn.Module, example: torch.Tensor) -> None:
        import warnings

        super().__init__()
        self.eager = eager
        self.shape = tuple(example.shape)
        with warnings.catch_warnings(), torch.inference_mode():
            warnings.simplefilter('ignore')  # TorchScript's tracer and deprecation notices
            self.frozen = torch.jit.freeze(torch.jit.trace(eager, example, check_trace=False))
            for _ in range(FREEZE_WARMUP_RUNS):  # the profiling executor optimises the graph
                self.frozen(example)

    def forward(self, slices: torch.Tensor) -> torch.Tensor:
        if tuple(slices.shape) == self.shape:
            return self.frozen(slices)
        return self.eager(slices)


#: Calls a frozen graph needs before the profiling executor has specialised it.
FREEZE_WARMUP_RUNS = 3


def build_path(model: ForestLPR, path: str, grid: int | None = None) -> torch.nn.Module:
    """A copy of ``model`` for ``path`` (see the module docstring); ``model`` is untouched.

    ``grid``: the BEV size G the frozen paths are traced for (default: the model's input).
    """
    if path.endswith(FROZEN):
        eager_path = path.removesuffix(FROZEN)
        size = grid or model.config.image_size
        example = torch.zeros((1, model.num_slices, size, size))
        eager = build_path(model, eager_path)
        return FrozenForShape(eager, example)
    if path == 'bf16':
        trunk = copy.deepcopy(model).eval()
        trunk.backbone.to(torch.bfloat16)
        return _faster_kernels(trunk)
    if path in ('int8', 'int8_mlp'):
        import warnings

        from torch.ao import quantization

        layers = dict.fromkeys(int8_layers(model, path), quantization.per_channel_dynamic_qconfig)
        size = model.config.image_size  # the same scales whatever the BEV grid
        calibration = torch.from_numpy(
            np.stack(
                [
                    synthetic_slices(model.num_slices, size, seed=CALIBRATION_SEED + k)
                    for k in range(CALIBRATION_INPUTS)
                ]
            )
        )
        smoothed = smooth_activations(model, calibration)
        with warnings.catch_warnings():
            warnings.simplefilter('ignore')  # torch.ao.quantization's deprecation notice
            return quantization.quantize_dynamic(smoothed, layers, dtype=torch.qint8)
    if path == 'fp32':
        return model
    raise BadConfig(f'unknown inference path {path!r}')


def _faster_kernels(model: ForestLPR) -> ForestLPR:
    """``model`` (a copy of its own) with the kernels that measured faster on the bf16
    trunk: attention as explicit products instead of the fused kernel (146 tokens, 3
    heads: 21.4 against 22.2 ms per submap, the same probe cosine) and GeM's power by
    exp and log (``GeM.exp_log``: -0.9 ms)."""
    for block in model.backbone.blocks:
        if hasattr(block.attn, 'fused_attn'):
            block.attn.fused_attn = False
    for module in model.modules():
        if isinstance(module, GeM):
            module.exp_log = True
    return model


def int8_layers(model: ForestLPR, path: str) -> list[str]:
    """Names of the Linear layers the ``int8`` / ``int8_mlp`` path quantises: in every
    transformer block fc1 (and qkv for ``int8``), and fc2 in the later half of the blocks.

    fc1 and qkv read a LayerNorm's output, whose range :func:`smooth_activations` moves into
    the weights; fc2 reads a GELU's, which nothing can absorb, and its per-tensor error is
    largest in the first blocks (shipped weights, AMD EPYC: 2.1e-4 of cosine for block 1's
    fc2, 0.5e-4 for block 4's). With every fc2 quantised the descriptors of simulated BEVs
    had mean cosine 0.99881 to fp32 on the fresh worlds; with the later half 0.99934.
    """
    blocks = len(model.backbone.blocks)
    names = []
    for name, module in model.named_modules():
        if not isinstance(module, torch.nn.Linear) or not name.startswith('backbone.blocks.'):
            continue
        index = int(name.split('.')[2])
        if (
            name.endswith('.mlp.fc1')
            or (name.endswith('.attn.qkv') and path == 'int8')
            or (name.endswith('.mlp.fc2') and index >= blocks // 2)
        ):
            names.append(name)
    return names


#: SmoothQuant's migration strength: 0 leaves the activations as they are, 1 moves all of
#: their range into the weights.
SMOOTHING_ALPHA = 0.5
#: Synthetic inputs whose activations set the smoothing scales (seeds apart from the probes').
CALIBRATION_INPUTS = 8
CALIBRATION_SEED = 100


def smooth_activations(
    model: ForestLPR, calibration: torch.Tensor, alpha: float = SMOOTHING_ALPHA
) -> ForestLPR:
    """A copy of ``model`` with the input range of every transformer block's qkv and fc1
    layer moved from the activations into the weights (SmoothQuant, Xiao et al. 2023).

    Per-tensor int8 activations lose the small channels to the few large ones; each input
    channel j is divided by ``s_j = max|x_j|^alpha / max|W_:j|^(1 - alpha)`` (``x`` over
    ``calibration``) inside the LayerNorm before the layer (its weight and bias) and its
    weight column multiplied by it. In fp32 the result is the same function to rounding;
    quantised, the per-channel weights absorb the range. On the shipped weights, with every
    qkv and MLP layer quantised, it moved the probe cosine from 0.99877 to 0.99914 (AMD
    EPYC, AVX2).
    """
    smoothed = copy.deepcopy(model).eval()
    pairs = [
        (block.norm1, block.attn.qkv)
        for block in smoothed.backbone.blocks
        if hasattr(block, 'norm1') and hasattr(block.attn, 'qkv')
    ] + [
        (block.norm2, block.mlp.fc1)
        for block in smoothed.backbone.blocks
        if hasattr(block, 'norm2') and hasattr(block.mlp, 'fc1')
    ]
    pairs = [
        (norm, linear)
        for norm, linear in pairs
        if isinstance(norm, torch.nn.LayerNorm) and norm.elementwise_affine
    ]
    ranges: dict[int, torch.Tensor] = {}

    def record(module: torch.nn.Module, inputs: tuple[torch.Tensor, ...], _output) -> None:
        values = inputs[0].detach().abs().reshape(-1, inputs[0].shape[-1]).amax(dim=0)
        key = id(module)
        ranges[key] = torch.maximum(ranges[key], values) if key in ranges else values

    hooks = [linear.register_forward_hook(record) for _norm, linear in pairs]
    try:
        with torch.inference_mode():
            smoothed(calibration)
    finally:
        for hook in hooks:
            hook.remove()
    with torch.no_grad():
        for norm, linear in pairs:
            activation = ranges[id(linear)].clamp(min=1e-5)
            weight = linear.weight.abs().amax(dim=0).clamp(min=1e-5)
            scale = (activation**alpha / weight ** (1.0 - alpha)).clamp(min=1e-5)
            norm.weight.div_(scale)
            if norm.bias is not None:
                norm.bias.div_(scale)
            linear.weight.mul_(scale)
    return smoothed


def run_path(model: torch.nn.Module, path: str, slices: torch.Tensor) -> torch.Tensor:
    """Unit descriptors (B, D) float32 of ``slices`` (B, S, G, G) float32 on ``path``."""
    if path == 'fp32':
        return model(slices)
    return F.normalize(model(slices), dim=-1)


def describe_inference_path(extractor: object) -> str:
    """One log line: the path an extractor chose, and what was measured to choose it."""
    path = getattr(extractor, 'precision', 'unknown')
    threads = getattr(extractor, 'threads', '?')
    measured = getattr(extractor, 'paths_ms', {}) or {}
    cosine = getattr(extractor, 'probe_cosine', 1.0)
    line = f'inference path: {path}, {threads} threads'
    if measured:
        timings = ', '.join(f'{name} {ms:.1f}' for name, ms in measured.items())
        line += f' (ms per submap measured at start-up: {timings}; cosine to fp32 {cosine:.5f})'
    else:
        line += ' (fixed, not measured)'
    return (
        line
        + f'; CPU capability {torch.backends.cpu.get_cpu_capability()}, native bf16 '
        + ('yes' if native_bf16() else 'no')
    )


def release_free_memory() -> None:
    """Return freed heap pages to the OS (glibc ``malloc_trim``; no-op elsewhere).

    Building the bf16 copy and the probe leave tens of MB of freed but mapped memory behind.
    """
    try:
        ctypes.CDLL('libc.so.6').malloc_trim(0)
    except (OSError, AttributeError):
        pass


def rotate_slices(slices: np.ndarray, angle_deg: float) -> np.ndarray:
    """Rotate a BEV stack ``(S, G, G)`` about the grid centre (the sensor) by ``angle_deg``.

    Multiples of 90 degrees use ``np.rot90`` (exact); other angles resample bilinearly
    (scipy.ndimage.rotate, zeros outside). The submap is a 30 m disc inside the 60 m square,
    so nothing inside the disc leaves the grid.
    """
    array = np.asarray(slices, dtype=np.float32)
    quarter = angle_deg / 90.0
    if math.isclose(quarter, round(quarter), abs_tol=1e-9):
        return np.ascontiguousarray(np.rot90(array, k=int(round(quarter)) % 4, axes=(1, 2)))
    from scipy import ndimage

    rotated = ndimage.rotate(array, angle_deg, axes=(2, 1), reshape=False, order=1, cval=0.0)
    return np.clip(rotated, 0.0, 1.0).astype(np.float32)


def rotation_consistency(
    describe: Callable[[np.ndarray], np.ndarray],
    slices: np.ndarray,
    angles_deg: Sequence[float] = (90.0, 180.0, 270.0, 30.0, 45.0, 135.0),
) -> dict[float, float]:
    """Cosine similarity of ``describe(slices)`` and ``describe(rotated slices)`` per angle.

    The yaw invariance the paper expects from GeM and rotation augmentation: a trained
    model should keep these close to 1. Read them against the cosine between descriptors
    of *different* places: an untrained network maps every input to nearly the same
    descriptor (cosine ~0.9996 for any pair), so only the gap between the two means
    anything.
    """
    reference = np.asarray(describe(slices), dtype=np.float64)
    result = {}
    for angle in angles_deg:
        other = np.asarray(describe(rotate_slices(slices, angle)), dtype=np.float64)
        denom = np.linalg.norm(reference) * np.linalg.norm(other)
        result[float(angle)] = float(reference @ other / denom) if denom > 0 else 0.0
    return result
