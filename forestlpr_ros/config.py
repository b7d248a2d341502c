"""The one typed configuration of forestlpr_ros, a section per stage.

Defaults are the paper's (Shen et al., CVPR 2025). The YAML file, ROS parameters (dotted
names such as ``preprocess.csf.cloth_resolution``) and CLI ``--set key=value`` overrides all
map onto these dataclasses; unknown keys and wrong types raise :class:`BadConfig`.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar, Literal, TypeVar

import yaml

from forestlpr_ros.errors import BadConfig
from forestlpr_ros.ros.node_config import NodeConfig
from forestlpr_ros.schema import check_section, live_setting, require, setting

T = TypeVar('T')

#: Sections baked into a checkpoint: what the weights expect, never overridden.
CHECKPOINT_SECTIONS: tuple[str, ...] = ('model', 'bev')


@dataclass
class DenoiseConfig:
    """Statistical outlier removal: drop points far from their neighbours.

    A point goes when its mean distance to its ``neighbors`` nearest points exceeds the
    cloud's mean + ``std_ratio`` * std. ``method='statistical'``: exact (KD-tree, slow);
    ``method='voxel'``: that distance estimated from point counts in 3x3x3 blocks of
    ``voxel_size`` cells (fast; see preprocessing/denoise.py).
    """

    WHERE: ClassVar[str] = 'preprocess.denoise'

    enabled: bool = setting(True, '', 'statistical outlier removal before ground segmentation')
    neighbors: int = setting(8, '[1, 1000]', 'neighbours per point for outlier removal')
    std_ratio: float = setting(
        3.0, '(0, 100]', 'outlier if mean neighbour distance > mean + ratio * std'
    )
    method: Literal['voxel', 'statistical'] = setting(
        'voxel', '', "'voxel' (block counts, fast) or 'statistical' (exact KD-tree)"
    )
    voxel_size: float = setting(0.5, '(0, inf)', "cell size of the 'voxel' method (m)")

    def __post_init__(self) -> None:
        check_section(self)


@dataclass
class CSFConfig:
    """Cloth ground segmentation (CSF's settings, paper resolution).

    ``method='grid'`` (default): the cloth settled as a membrane on the grid of lowest
    points, all nodes updated at once per iteration (preprocessing/cloth.py, ~1.5 ms);
    ``grid_lift`` is how far it may rise per node spacing squared (stiffness: smaller spans
    trunks and shrubs more stiffly).
    ``method='library'``: the CSF library's own simulation (the paper's; ~250 ms), kept as
    the reference; ``candidates`` and ``threads`` apply to it only. ``candidates='lowest'``:
    CSF on the lowest point of each cloth cell, then every point classified against that
    cloth; ``'all'``: CSF on every point (see preprocessing/ground.py). ``threads``: OpenMP
    threads inside CSF (1 is deterministic and immune to spin-wait contention).
    """

    WHERE: ClassVar[str] = 'preprocess.csf'

    method: Literal['grid', 'library'] = setting(
        'grid', '', "ground cloth: 'grid' (array cloth, fast) or 'library' (CSF itself)"
    )
    grid_lift: float = setting(
        0.005, '(0, 1]', "grid cloth's rise per node spacing squared (m; stiffness)"
    )
    cloth_resolution: float = setting(
        0.3, '[0.05, 10]', 'CSF cloth grid resolution in metres (paper: 0.3)'
    )
    rigidness: int = setting(3, '[1, 3]', 'CSF cloth rigidness (1 steep .. 3 flat terrain)')
    time_step: float = setting(0.65, '(0, 10]', 'CSF simulation time step')
    class_threshold: float = setting(
        0.5, '(0, 10]', 'CSF ground classification threshold in metres'
    )
    iterations: int = setting(500, '[1, 10000]', 'CSF maximum iterations')
    slope_smooth: bool = setting(True, '', 'CSF slope post-processing')
    candidates: Literal['lowest', 'all'] = setting(
        'lowest', '', 'points CSF sees: the lowest of each cloth cell or all'
    )
    threads: int = setting(1, '[1, inf)', 'OpenMP threads inside the CSF library')

    def __post_init__(self) -> None:
        check_section(self)


@dataclass
class HeightConfig:
    """Height-offset removal: h = z - inverse-square-weighted ground height nearby."""

    WHERE: ClassVar[str] = 'preprocess.height'

    radius: float = setting(3.0, '(0, 100]', 'initial xy search radius for ground points (m)')
    radius_step: float = setting(
        1.0, '(0, 100]', 'radius growth when no ground point is found (m)'
    )
    radius_max: float = setting(
        10.0, '(0, 1000]', 'largest search radius; points beyond it are dropped (m)'
    )
    method: Literal['terrain', 'exact'] = setting(
        'terrain', '', 'height normalisation: per-cell terrain model or exact formula'
    )
    terrain_cell: float = setting(0.5, '(0, 10]', 'terrain model cell size (m)')

    def __post_init__(self) -> None:
        check_section(self)
        require(
            self.radius_max >= self.radius,
            f'height.radius_max ({self.radius_max!r}) must be >= height.radius ({self.radius!r})',
        )


@dataclass
class PreprocessConfig:
    """Points in the submap frame -> height-normalised points of the 1-6 m band."""

    WHERE: ClassVar[str] = 'preprocess'

    denoise: DenoiseConfig = field(default_factory=DenoiseConfig)
    csf: CSFConfig = field(default_factory=CSFConfig)
    height: HeightConfig = field(default_factory=HeightConfig)
    crop_radius: float = setting(
        30.0, '(0, 1000]', 'keep points within this xy radius of the sensor (m)'
    )
    h_min: float = setting(1.0, '[-10, 100]', 'lowest normalised height kept (m above ground)')
    h_max: float = setting(6.0, '[-10, 100]', 'highest normalised height kept (m above ground)')
    min_points: int = setting(
        100, '[1, 1e8]', 'fewer points than this after preprocessing: rejected'
    )
    max_extent: float = setting(
        2000.0, '(0, 1e6]', 'coordinates beyond this magnitude (m): submap rejected'
    )
    min_ground_points: int = setting(
        10, '[1, inf)', 'fewer ground points than this: submap rejected'
    )

    def __post_init__(self) -> None:
        check_section(self)
        require(self.h_max > self.h_min, 'preprocess.h_max must be > preprocess.h_min')


@dataclass
class BevConfig:
    """BEV density slices: S slices of dh metres, cells of res metres over size metres."""

    WHERE: ClassVar[str] = 'bev'

    size: float = setting(60.0, '(0, 1000]', 'BEV image extent, centred on the sensor (m)')
    resolution: float = setting(0.5, '(0, 10]', 'BEV cell size (m)')
    z_min: float = setting(1.0, '[-10, 100]', 'bottom of the lowest BEV slice (m above ground)')
    slice_height: float = setting(1.0, '(0, 100]', 'height of one BEV slice (m)')
    num_slices: int = setting(5, '[1, 64]', 'number of BEV density slices')

    def __post_init__(self) -> None:
        check_section(self)
        cells = self.size / self.resolution
        require(
            abs(cells - round(cells)) < 1e-6,
            f'bev.size / bev.resolution must be a whole number of cells, got {cells!r}',
        )

    @property
    def grid_cells(self) -> int:
        return int(round(self.size / self.resolution))

    @property
    def z_max(self) -> float:
        return self.z_min + self.num_slices * self.slice_height


@dataclass
class ModelConfig:
    """The ForestLPR network (paper preset by default; see forestlpr_ros.model.presets).

    ``stem='patch'``: DeiT's patch embedding (the paper's); ``'conv'``: a small
    convolutional stem with the same token grid (forestlpr_ros.model.network.ConvStem);
    ``'polar'``: tokens on rings x sectors, positions by ring and circular sector offset, so
    the descriptor is invariant to yaw (forestlpr_ros.model.network.PolarStem).
    ``pooling='rings'`` (polar stem only) adds a per-ring summary of the patch tokens to the
    paper's GeM aggregation (forestlpr_ros.model.network.RingPooling). ``whitening``: the
    descriptor passes through a linear whitening fitted on training descriptors in closed
    form (forestlpr_ros.training.whitening). ``yaw_phases`` P > 1 (polar stem): the descriptor
    is the mean of those of the BEV turned by 0, 1/P, ..., (P-1)/P of a sector (before the
    whitening): a turn inside a sector moves content across the patch borders, and P
    phases cost P forward passes (one batch). ``canonical_yaw`` k > 0 (polar stem): the BEV
    is first turned by the phase of its k-th angular harmonic of density, divided by k (at most
    half a period of 360 / k degrees), so that two views of a place from any two headings
    meet the sector borders alike (k must divide the number of sectors, so the turns left
    are whole sectors, which the stem ignores). ``heading_shifts`` (BEV cells, each > 0): the
    descriptor is the mean of the whitened descriptors of the BEV and of its copies moved by
    +- each value along the sensor's x axis (1 + 2 n passes, one batch): a revisit's nearest
    submap lies up to half a keyframe spacing ahead or behind along the path, which moves the
    polar image's centre (and the descriptor) more than anything else between two visits.
    ``heading_centre`` false leaves the unmoved BEV out of that mean (2 n passes): copies
    spread along the path then sample it evenly without weighting its middle twice.
    ``ring_spectrum`` w > 0 (``pooling='rings'``): the descriptor is the pooled one (weight
    ``1 - w``) beside the ring spectra of the patch tokens (weight ``w``): per ring and
    reduced channel the magnitudes of circular harmonics 0..``ring_spectrum_harmonics`` over
    the sectors, averaged over the copies like the rest (see RingPooling.spectrum). GeM
    forgets where things are; the spectra keep how each ring's content is laid out around
    the sensor, and a yaw by whole sectors still changes nothing. D grows by rings x
    (harmonics + 1) x the reduced channels, or by ``ring_spectrum_dim`` when the spectra are
    projected on that many learned axes (a linear head fitted on training worlds after
    training, forestlpr_ros.training.spectrum_head; identity-like until fitted).
    ``ring_spectrum_reduce``: the head also holds its own linear reduction of the tokens to
    the reduced channels, fitted with it (a copy of the ring pooling's until then): the
    pooling's reduction was trained for the mean and the first harmonics of a ring, not for
    how a place differs from its neighbours a few metres away.
    ``side_view`` v > 0: beside the descriptor of the whole BEV (weight ``1 - v``) the same
    descriptor of the BEV with its front and rear sectors of ``side_view_blank_deg`` each
    blanked (weight ``v``); D and the passes double. A sensor with a blind sector behind it
    (a legged robot's body, the operator of a handheld payload) sees, on a revisit from the
    opposite heading, the side of a place it did not see the first time: what both views
    hold are the side sectors, which the second part describes alone (with
    ``side_view_copies`` false in one pass, without the heading copies and yaw phases, at a
    fraction of the cost; with ``side_view_tokens`` from the whole view's own tokens of the
    side sectors, at no pass of its own). ``side_view_dim`` k > 0: the two parts projected
    on k axes (fitted on training descriptors, forestlpr_ros.training.side_view), so that D,
    the database and its searches stay as without the side view.
    """

    WHERE: ClassVar[str] = 'model'

    variant: Literal['paper', 'single', 'concat', 'maxpool', 'no_interaction'] = setting(
        'paper', '', 'network variant (paper or an ablation)'
    )
    stem: Literal['patch', 'conv', 'polar'] = setting(
        'patch', '', "token stem: DeiT's patch embedding, a convolutional stem or polar tokens"
    )
    image_size: int = setting(
        480, '[16, 4096]', 'network input size in pixels (slices are resized)'
    )
    patch_size: int = setting(16, '[1, 256]', 'ViT patch size in pixels')
    embed_dim: int = setting(384, '[8, 4096]', 'ViT token width')
    depth: int = setting(12, '[1, 64]', 'ViT layers')
    num_heads: int = setting(6, '[1, 64]', 'ViT attention heads')
    mlp_ratio: float = setting(4.0, '[0.5, 16]', 'ViT MLP width / token width')
    levels: tuple[int, ...] = setting(
        (2, 7, 12), '', 'ViT layers whose tokens are concatenated (1-based)'
    )
    output_dim: int = setting(1024, '[1, 16384]', 'descriptor dimension D')
    pooling: Literal['gem', 'rings'] = setting(
        'gem', '', "aggregation: the paper's GeM, or GeM plus per-ring token summaries (polar)"
    )
    gem_p: float = setting(3.0, '[0.1, 100]', 'GeM pooling exponent')
    whitening: bool = setting(
        False, '', 'a learned whitening of the descriptor (fitted after training)'
    )
    yaw_phases: int = setting(
        1, '[1, 8]', 'descriptors averaged over the BEV turned by fractions of a polar sector'
    )
    canonical_yaw: int = setting(
        0, '[0, 64]', 'angular harmonic whose phase turns the BEV before the polar stem (0: off)'
    )
    heading_shifts: tuple[float, ...] = setting(
        (), '', 'descriptors averaged over the BEV moved by +- each (cells) along the heading'
    )
    heading_centre: bool = setting(
        True, '', 'with heading_shifts: the unmoved BEV is one of the averaged copies'
    )
    ring_spectrum: float = setting(
        0.0, '[0, 1)', 'weight of the ring spectra of the tokens in the descriptor (0: off)'
    )
    ring_spectrum_harmonics: int = setting(
        6, '[0, 64]', 'with ring_spectrum: the circular harmonics 0..K kept per ring'
    )
    ring_spectrum_dim: int = setting(
        0,
        '[0, 16384]',
        'with ring_spectrum: learned axes the spectra are projected on (0: raw)',
    )
    ring_spectrum_reduce: bool = setting(
        False,
        '',
        "with ring_spectrum_dim: the spectra read the tokens through the head's own learned "
        "reduction instead of the ring pooling's",
    )
    side_view: float = setting(
        0.0,
        '[0, 1)',
        'weight of the descriptor of the side sectors alone (front and rear blanked) beside '
        'that of the whole BEV (0: off)',
    )
    side_view_blank_deg: float = setting(
        120.0, '(0, 180)', 'with side_view: the width of the front and of the rear sector blanked'
    )
    side_view_copies: bool = setting(
        True,
        '',
        'with side_view: the side view described with the heading copies and yaw phases too '
        '(false: one pass of the blanked BEV)',
    )
    side_view_dim: int = setting(
        0, '[0, 16384]', 'with side_view: axes the two parts are projected on (0: none, D doubles)'
    )
    side_view_tokens: bool = setting(
        False,
        '',
        "with side_view: the side part pooled from the whole view's tokens of the side sectors "
        '(no passes of its own) instead of passes of the blanked BEV',
    )

    def __post_init__(self) -> None:
        self.levels = tuple(self.levels)
        self.heading_shifts = tuple(float(v) for v in self.heading_shifts)
        check_section(self)
        require(
            all(0.0 < v <= 64.0 for v in self.heading_shifts),
            f'model.heading_shifts must be BEV cells in (0, 64], got {self.heading_shifts!r}',
        )
        require(
            self.heading_centre or bool(self.heading_shifts),
            'model.heading_centre false needs model.heading_shifts (no copy would be left)',
        )
        require(
            self.image_size % self.patch_size == 0,
            'model.image_size must be a multiple of model.patch_size',
        )
        require(
            self.embed_dim % self.num_heads == 0,
            'model.embed_dim must be a multiple of model.num_heads',
        )
        require(len(self.levels) >= 1, 'model.levels must name at least one layer')
        require(
            self.pooling == 'gem' or self.stem == 'polar',
            "model.pooling 'rings' needs model.stem 'polar' (tokens on rings x sectors)",
        )
        require(
            self.yaw_phases == 1 or self.stem == 'polar',
            "model.yaw_phases > 1 needs model.stem 'polar' (its phases are of a sector)",
        )
        sectors = self.image_size // self.patch_size
        require(
            self.ring_spectrum == 0 or self.pooling == 'rings',
            "model.ring_spectrum needs model.pooling 'rings' (it reads the ring summaries' "
            'reduced tokens)',
        )
        require(
            self.ring_spectrum_dim == 0 or self.ring_spectrum > 0,
            'model.ring_spectrum_dim needs model.ring_spectrum > 0 (it projects the spectra)',
        )
        require(
            not self.ring_spectrum_reduce or self.ring_spectrum_dim > 0,
            'model.ring_spectrum_reduce needs model.ring_spectrum_dim > 0 (it is fitted with '
            'the head)',
        )
        require(
            self.side_view_dim == 0 or self.side_view > 0,
            'model.side_view_dim needs model.side_view > 0 (it projects the two parts)',
        )
        require(
            not self.side_view_tokens or self.side_view_copies,
            'model.side_view_tokens reads the tokens of the heading copies; '
            'model.side_view_copies false describes the side view in a pass of its own',
        )
        require(
            not self.side_view_tokens or self.canonical_yaw == 0,
            'model.side_view_tokens needs model.canonical_yaw 0 (the sectors it keeps are '
            "the sensor's)",
        )
        require(
            self.ring_spectrum == 0 or self.ring_spectrum_harmonics <= sectors // 2,
            f'model.ring_spectrum_harmonics must be at most half the {sectors} sectors, got '
            f'{self.ring_spectrum_harmonics!r}',
        )
        require(
            self.canonical_yaw == 0
            or (self.stem == 'polar' and sectors % self.canonical_yaw == 0),
            f"model.canonical_yaw must be 0 or divide the polar stem's {sectors} sectors "
            f"(model.stem 'polar'), got {self.canonical_yaw!r}",
        )
        require(
            all(1 <= level <= self.depth for level in self.levels),
            f'model.levels must lie in [1, depth={self.depth}], got {self.levels!r}',
        )

    def without_spectrum_head(self, ring_spectrum: float = 0.0) -> ModelConfig:
        """This configuration with the fitted spectrum head off (its axes and its own token
        reduction go together), the raw ring spectra at weight ``ring_spectrum`` (0: none) and
        no side view (its part repeats the whole one's): what the head's and the whitening's
        fits describe with."""
        return dataclasses.replace(
            self,
            ring_spectrum=ring_spectrum,
            ring_spectrum_dim=0,
            ring_spectrum_reduce=False,
            side_view=0.0,
            side_view_dim=0,
            side_view_tokens=False,
        )


@dataclass
class DatabaseConfig:
    """The place database (faiss) and which entries a query may match.

    ``index``: 'flat' is exact inner product (fast enough up to ~100k entries); 'ivf' stays
    exact until ``ivf_train_size`` entries, then trains an inverted file (``ivf_nlist`` lists,
    ``ivf_nprobe`` probed per query) for millions of entries; 'hnsw' is a graph index (slow
    to build on few cores). Exclusion: an entry of the query's own run is eligible only when
    it is >= ``exclude_recent_s`` seconds and >= ``exclude_recent_n`` submaps older than the
    query (0 disables either); entries of other runs have no time exclusion.
    ``search_scope``: 'all', 'same_run' (loop closure only) or 'other_runs'
    (re-localisation only). ``threads``: faiss OpenMP threads (0 keeps faiss' default; 1 is
    the fastest for one query at a time on a shared CPU). The index's structure is fixed
    once built; the search settings may change while the node runs.
    """

    WHERE: ClassVar[str] = 'database'

    index: Literal['flat', 'hnsw', 'ivf'] = setting(
        'flat', '', 'faiss index: exact inner product (flat) or approximate (hnsw, ivf)'
    )
    hnsw_m: int = setting(32, '[2, 256]', 'HNSW graph degree')
    hnsw_ef_search: int = live_setting(64, '[1, 1e5]', 'HNSW search breadth')
    exclude_recent_s: float = live_setting(
        600.0, '[0, 1e9]', 'only submaps older than the query by this much match (s)'
    )
    exclude_recent_n: int = live_setting(
        0, '[0, 1e9]', 'only submaps at least this many submaps back match'
    )
    top_k: int = live_setting(25, '[1, 1e4]', 'candidates retrieved per query')
    ivf_nlist: int = setting(1024, '[1, 1e6]', 'IVF inverted lists (ivf index)')
    ivf_nprobe: int = live_setting(16, '[1, 1e6]', 'IVF lists probed per query')
    ivf_train_size: int = setting(
        50_000, '[1, 1e9]', 'entries before the IVF index is trained (exact until then)'
    )
    search_scope: Literal['all', 'same_run', 'other_runs'] = live_setting(
        'all', '', 'which mapping runs a query may match'
    )
    threads: int = live_setting(1, '[0, 1024]', 'faiss OpenMP threads (0: faiss default)')

    def __post_init__(self) -> None:
        check_section(self)
        require(
            self.ivf_nprobe <= self.ivf_nlist,
            f'database.ivf_nprobe must be in [1, ivf_nlist], got {self.ivf_nprobe!r}',
        )
        require(
            self.ivf_train_size >= self.ivf_nlist,
            f'database.ivf_train_size must be >= ivf_nlist, got {self.ivf_train_size!r}',
        )


@dataclass
class PolicyConfig:
    """Which top-1 candidates become published loop closures.

    Top-1 accepted when its cosine distance < ``distance_threshold``; with ``ratio_test`` > 0
    also when d1 <= ratio_test * d2, d2 the best match from a different place (>=
    ``ratio_min_separation_m`` apart when both poses are known, else >=
    ``ratio_min_separation_s`` apart in time within one run); and at most one published
    closure per ``min_spacing_s`` seconds of query time.

    The default threshold is the shipped pipeline's operating point: the highest recall of
    published closures at precision 1.0 on the held-out evaluation worlds (``forestlpr
    evaluate --closures``; docs/model_card.md) came with no descriptor gate at all (2.0): the
    nearest ``verification.rerank_top_k`` are re-ranked and verified, and verification keeps
    the output clean. The descriptor's own max-F1 point (0.044) is in the checkpoint's
    metadata.
    """

    WHERE: ClassVar[str] = 'policy'

    distance_threshold: float = live_setting(
        2.0, '[0, 2]', 'accept the top-1 below this cosine distance (1 - cos)'
    )
    ratio_test: float = live_setting(
        0.0, '[0, 1]', 'ratio test best / best-other-place distance (0: off)'
    )
    ratio_min_separation_s: float = live_setting(
        30.0, '[0, 1e9]', 'a "different place" for the ratio test is this far (s)'
    )
    min_spacing_s: float = live_setting(
        0.0, '[0, 1e9]', 'minimum time between two published closures (s)'
    )
    ratio_min_separation_m: float = live_setting(
        10.0, '[0, 1e6]', 'a "different place" for the ratio test is this far (m)'
    )

    def __post_init__(self) -> None:
        check_section(self)


@dataclass
class VerificationConfig:
    """Geometric verification of an accepted candidate (BEV correlation + ICP).

    Yaw by rotating the query's band image through ``yaw_steps`` angles at ``coarse_cell``
    metres (best ``refine_candidates`` refined at the BEV resolution), translations up to
    ``max_translation`` m by FFT correlation; then point-to-plane ICP on points downsampled
    to ``voxel_size`` (band) / ``ground_voxel_size`` (ground), at most ``max_points``.
    Accepted when fitness (share of the query's band points with a match point within
    ``fitness_distance`` m) >= ``min_fitness``, the band points' RMSE over pairs within
    ``icp_max_distance`` <= ``max_rmse`` and the BEV correlation >= ``min_correlation``, and
    the verified horizontal offset between the two submaps is <= ``max_offset`` m: a pair of
    60 m submaps 10 m apart still registers, but it is not a revisit (the evaluation's 3 m),
    and back ends such as LIO-SAM re-run ICP from the two keyframes' poses.

    ``candidates``: when the accepted top-1 fails verification, the next nearest database
    matches (each still under ``policy.distance_threshold``) are verified in turn, up to this
    many in all; the first one accepted is published.

    ``rerank_top_k``: before that, the nearest K matches under the threshold are re-ranked
    by the best correlation of their band images with the query's (``rerank_yaw_steps``
    yaws over the full circle, shifts up to ``rerank_max_shift`` m, ``rerank_cell`` m
    cells), so the candidates verified are those whose trunks line up best; 0 or 1 keeps the
    descriptor's order. Re-ranked candidates whose correlation is below
    ``rerank_min_correlation`` are not verified at all (another place: it saves the
    registration's time).

    ``highpass_m``: every band image correlated (re-ranking and verification) first loses
    its Gaussian blur of this sigma (m): the density blob every submap has around its
    sensor (a thicket seen by a tilted handheld scanner) otherwise lines up with any other
    place's blob; trunks and bushes, smaller than that, stay. Correlations are of the
    filtered images, so ``min_correlation`` and ``rerank_min_correlation`` are on that
    scale (other places ~0.05-0.1). ``min_contrast``: an accepted pose must pair at least
    this share of band points more than the best pose 10 degrees or 1 m off it does (a right
    alignment is a peak of the fitness; dense clutter pairs points under any nearby pose;
    0.021 since session 12: karawatha's two wrong places at 0.0204-0.0206, its true ones from
    0.0214).
    ``registration``: ``'yaw'`` rotates about z only (x, y, z and yaw are estimated): the
    pipeline's submaps are level (the ground segmentation assumes z up), and a free roll
    and pitch tilted the estimate by 2-5 degrees in dense understorey (karawatha, where the
    true relative rotation is a yaw); ``'full'`` estimates roll and pitch too.
    Every field may change while the node runs.
    """

    WHERE: ClassVar[str] = 'verification'

    enabled: bool = live_setting(
        True, '', 'geometric verification (BEV correlation + ICP) of candidates'
    )
    candidates: int = live_setting(
        5, '[1, 100]', 'matches verified, nearest first, until one is accepted'
    )
    rerank_top_k: int = live_setting(
        50, '[0, inf)', 'nearest matches re-ranked by band-image correlation (0: off)'
    )
    rerank_cell: float = live_setting(1.0, '(0, inf)', 'cell size of the re-ranking (m)')
    rerank_yaw_steps: int = live_setting(36, '[4, inf)', 'yaws tried by the re-ranking')
    rerank_max_shift: float = live_setting(
        4.0, '[0, inf)', 'largest shift the re-ranking searches (m)'
    )
    rerank_min_correlation: float = live_setting(
        0.1, '[0, 1]', 're-ranked candidates below this are not verified'
    )
    yaw_steps: int = live_setting(72, '[4, 3600]', 'yaw hypotheses tried by the BEV correlation')
    icp_max_distance: float = live_setting(1.0, '(0, 100]', 'ICP correspondence distance (m)')
    icp_iterations: int = live_setting(30, '[1, 1e4]', 'ICP iterations')
    voxel_size: float = live_setting(0.3, '(0, 10]', 'voxel size of the registration clouds (m)')
    min_fitness: float = live_setting(
        0.3, '[0, 1]', 'reject below this ICP fitness (inlier fraction)'
    )
    max_rmse: float = live_setting(0.5, '(0, 100]', 'reject above this ICP inlier RMSE (m)')
    ground_voxel_size: float = live_setting(
        1.0, '(0, 100]', 'voxel size of the ground points for ICP (m)'
    )
    coarse_cell: float = live_setting(
        1.0, '(0, 100]', 'cell size of the coarse yaw / translation search (m)'
    )
    max_translation: float = live_setting(
        15.0, '(0, 1000]', 'largest translation the BEV correlation searches (m)'
    )
    refine_candidates: int = live_setting(
        3, '[1, 1000]', 'coarse yaw hypotheses refined at BEV resolution'
    )
    normal_radius: float = live_setting(
        1.0, '(0, 100]', 'normal estimation radius for point-to-plane ICP (m)'
    )
    max_points: int = live_setting(20_000, '[1, 1e8]', 'at most this many points per cloud in ICP')
    icp_source_points: int = live_setting(
        2000, '[10, inf)', 'query points ICP aligns per iteration'
    )
    min_points: int = live_setting(
        50, '[1, 1e8]', 'fewer points than this: the pair cannot be verified'
    )
    min_correlation: float = live_setting(
        0.08, '[0, 1]', 'reject below this (high-passed) BEV correlation'
    )
    fitness_distance: float = live_setting(
        0.3, '(0, inf)', 'a query point within this of a match point fits (m)'
    )
    max_offset: float = live_setting(
        3.0, '(0, inf)', 'reject a verified horizontal offset above this (m)'
    )
    min_contrast: float = live_setting(
        0.021, '[-1, 1]', 'reject a pose whose fitness is not this far above its neighbours'
    )
    highpass_m: float = live_setting(
        2.0, '[0, inf)', 'sigma of the blur removed from band images before correlation (m)'
    )
    registration: Literal['yaw', 'full'] = live_setting(
        'yaw', '', 'ICP rotation: about z only (level submaps) or roll, pitch and yaw'
    )
    workers: int = live_setting(0, '[0, 1024]', 'threads of its FFTs (0: every core)')

    def __post_init__(self) -> None:
        check_section(self)
        require(
            self.fitness_distance <= self.icp_max_distance,
            'verification.fitness_distance must be in (0, icp_max_distance]',
        )
        require(
            self.max_points >= self.min_points,
            'verification.max_points must be >= verification.min_points >= 1',
        )


@dataclass
class ForestLPRConfig:
    """The whole pipeline configuration: one section per stage, and the node's own
    (defined beside the node, forestlpr_ros/ros/node_config.py; it imports nothing of ROS)."""

    preprocess: PreprocessConfig = field(default_factory=PreprocessConfig)
    bev: BevConfig = field(default_factory=BevConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    database: DatabaseConfig = field(default_factory=DatabaseConfig)
    policy: PolicyConfig = field(default_factory=PolicyConfig)
    verification: VerificationConfig = field(default_factory=VerificationConfig)
    node: NodeConfig = field(default_factory=NodeConfig)

    def __post_init__(self) -> None:
        require(
            self.preprocess.h_min <= self.bev.z_min
            and self.bev.z_max <= self.preprocess.h_max + 1e-9,
            'bev slices must lie inside [preprocess.h_min, preprocess.h_max]',
        )


# ---------------------------------------------------------------------------------------------
# dict / YAML mapping


def _coerce(value: Any, annotation: Any, where: str) -> Any:
    origin = typing.get_origin(annotation)
    args = typing.get_args(annotation)
    if dataclasses.is_dataclass(annotation):
        if isinstance(value, annotation):
            return value
        if not isinstance(value, dict):
            raise BadConfig(f'{where} must be a mapping, got {value!r}')
        return from_dict(annotation, value, where)
    if origin is Literal:
        if value not in args:
            raise BadConfig(f'{where} must be one of {list(args)!r}, got {value!r}')
        return value
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        errors = []
        for arg in args:
            if arg is type(None):
                continue
            try:
                return _coerce(value, arg, where)
            except BadConfig as err:
                errors.append(str(err))
        raise BadConfig(errors[0] if errors else f'{where}: bad value {value!r}')
    if origin in (tuple, list):
        if not isinstance(value, (list, tuple)):
            raise BadConfig(f'{where} must be a list, got {value!r}')
        item_type = args[0] if args else Any
        items = [_coerce(item, item_type, f'{where}[{i}]') for i, item in enumerate(value)]
        return tuple(items) if origin is tuple else items
    if origin is dict:
        if not isinstance(value, dict):
            raise BadConfig(f'{where} must be a mapping, got {value!r}')
        return dict(value)
    if annotation is bool:
        if not isinstance(value, bool):
            raise BadConfig(f'{where} must be true or false, got {value!r}')
        return value
    if annotation is int:
        if isinstance(value, bool) or not isinstance(value, int):
            if isinstance(value, float) and value.is_integer():
                return int(value)
            raise BadConfig(f'{where} must be an integer, got {value!r}')
        return value
    if annotation is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise BadConfig(f'{where} must be a number, got {value!r}')
        return float(value)
    if annotation is str:
        if not isinstance(value, str):
            raise BadConfig(f'{where} must be a string, got {value!r}')
        return value
    return value


def coerce_value(value: Any, annotation: Any, where: str) -> Any:
    """``value`` as a field typed ``annotation`` holds it: integers for floats, whole floats
    for integers, lists for tuples, one of a Literal's choices; BadConfig naming ``where``
    otherwise."""
    return _coerce(value, annotation, where)


def from_dict(cls: type[T], data: dict[str, Any], where: str = '') -> T:
    """Build dataclass ``cls`` from a (nested) mapping; unknown keys are errors."""
    if not isinstance(data, dict):
        raise BadConfig(f'{where or "configuration"} must be a mapping, got {data!r}')
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls) if f.init}
    unknown = sorted(set(data) - names)
    if unknown:
        prefix = f'{where}.' if where else ''
        raise BadConfig(
            f'unknown configuration key {prefix}{unknown[0]!r}; known: {sorted(names)}'
        )
    kwargs = {}
    for key, value in data.items():
        kwargs[key] = _coerce(value, hints[key], f'{where}.{key}' if where else key)
    try:
        return cls(**kwargs)
    except TypeError as err:
        raise BadConfig(f'{where or cls.__name__}: {err}') from err


def to_dict(config: Any) -> dict[str, Any]:
    """Plain nested dict (tuples become lists) suitable for YAML and JSON."""

    def plain(value: Any) -> Any:
        if isinstance(value, dict):
            return {k: plain(v) for k, v in value.items()}
        if isinstance(value, (list, tuple)):
            return [plain(v) for v in value]
        return value

    return plain(dataclasses.asdict(config))


def flatten(config: Any) -> dict[str, Any]:
    """Dotted names -> values, e.g. ``{'preprocess.csf.cloth_resolution': 0.3, ...}``."""
    out: dict[str, Any] = {}

    def walk(prefix: str, value: Any) -> None:
        if isinstance(value, dict):
            for key, item in value.items():
                walk(f'{prefix}.{key}' if prefix else key, item)
        else:
            out[prefix] = value

    walk('', to_dict(config))
    return out


def with_overrides(config: T, overrides: dict[str, Any]) -> T:
    """A copy of ``config`` with dotted-name overrides applied and validated."""
    data = to_dict(config)
    for dotted, value in overrides.items():
        node = data
        parts = dotted.split('.')
        for part in parts[:-1]:
            if not isinstance(node.get(part), dict):
                raise BadConfig(f'unknown configuration key {dotted!r}')
            node = node[part]
        if parts[-1] not in node:
            raise BadConfig(f'unknown configuration key {dotted!r}')
        node[parts[-1]] = value
    return from_dict(type(config), data)


def parse_override(text: str) -> tuple[str, Any]:
    """``'model.variant=single'`` -> ``('model.variant', 'single')`` with YAML typing."""
    if '=' not in text:
        raise BadConfig(f'override must look like key=value, got {text!r}')
    key, raw = text.split('=', 1)
    return key.strip(), yaml.safe_load(raw)


def load_config(path: str | os.PathLike | None = None, cls: type[T] = ForestLPRConfig) -> T:
    """Defaults, updated from a YAML file if one is given (missing keys keep defaults)."""
    if path is None:
        return cls()
    path = Path(path)
    try:
        data = yaml.safe_load(path.read_text()) or {}
    except FileNotFoundError as err:
        raise BadConfig(f'configuration file not found: {str(path)!r}') from err
    except yaml.YAMLError as err:
        raise BadConfig(f'configuration file {str(path)!r} is not valid YAML: {err}') from err
    return from_dict(cls, data)


def save_config(config: Any, path: str | os.PathLike) -> None:
    """Write ``config`` as YAML atomically."""
    from forestlpr_ros.io.atomic import atomic_write_text

    atomic_write_text(Path(path), dump_config(config))


def dump_config(config: Any) -> str:
    return yaml.safe_dump(to_dict(config), sort_keys=False, default_flow_style=False)


def checkpoint_section_differences(stored: ForestLPRConfig, config: ForestLPRConfig) -> list[str]:
    """The checkpoint sections (:data:`CHECKPOINT_SECTIONS`) in which ``config`` differs from
    the checkpoint's ``stored`` configuration."""
    return [name for name in CHECKPOINT_SECTIONS if getattr(stored, name) != getattr(config, name)]


def check_checkpoint_sections(stored: ForestLPRConfig, config: ForestLPRConfig) -> None:
    """The checkpoint sections must be the checkpoint's (what the weights expect)."""
    for name in checkpoint_section_differences(stored, config):
        raise BadConfig(
            f"configuration section {name!r} differs from the checkpoint's: "
            f'{getattr(config, name)!r} vs {getattr(stored, name)!r}'
        )


def with_checkpoint_sections(config: ForestLPRConfig, stored: ForestLPRConfig) -> ForestLPRConfig:
    """``config`` with the checkpoint sections taken from the checkpoint's ``stored`` one."""
    return dataclasses.replace(
        config, **{name: getattr(stored, name) for name in CHECKPOINT_SECTIONS}
    )


def is_checkpoint_field(dotted: str) -> bool:
    """Whether the dotted name lies in a checkpoint section (``model.depth``, ``bev``)."""
    return dotted.split('.', 1)[0] in CHECKPOINT_SECTIONS


def config_hash(*sections: Any) -> str:
    """A short stable hash identifying sections (dataclasses or their plain dicts)."""
    payload = json.dumps(
        [s if isinstance(s, dict) else to_dict(s) for s in sections], sort_keys=True
    )
    return hashlib.sha256(payload.encode()).hexdigest()[:16]
