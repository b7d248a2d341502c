"""Typed configuration of the forest simulator, and the four presets.

The presets are shaped like the paper's datasets (docs/design.md §4): ``venman`` (tall, dense
eucalypt forest, few low bushes, handheld), ``karawatha`` (shorter trees, dense understory,
handheld), ``anymal`` (medium-height mixed forest with much low vegetation, quadruped) and
``botanic`` (short, sparse, park-like, wheeled robot). Units are metres, degrees, seconds and
months unless a name says otherwise. Every section validates itself and raises
:class:`~forestlpr_ros.errors.BadConfig` naming the bad value; dotted overrides work with
:func:`forestlpr_ros.config.with_overrides` (e.g. ``{'trees.density_per_ha': 900}``).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Literal

from forestlpr_ros.errors import BadConfig
from forestlpr_ros.schema import require

Range = tuple[float, float]


def _check_range(value: Range, name: str, low: float = 0.0, high: float = float('inf')) -> None:
    require(
        len(value) == 2 and low <= value[0] <= value[1] <= high,
        f'{name} must be (min, max) with {low} <= min <= max <= {high}, got {value!r}',
    )


@dataclass
class TerrainConfig:
    """Smooth relief (random Fourier modes) plus small-scale roughness, meshed on a lattice.

    ``max_slope_deg`` is the 99.9th percentile of the smooth relief's slope (the slope's two
    components are near-Gaussian; typical slopes are about a third of it).
    """

    max_slope_deg: float = 15.0
    relief_wavelength: Range = (40.0, 250.0)
    relief_modes: int = 24
    roughness_m: float = 0.08
    roughness_wavelength: Range = (1.5, 8.0)
    micro_roughness_m: float = 0.025
    resolution_m: float = 0.5

    def __post_init__(self) -> None:
        self.relief_wavelength = tuple(self.relief_wavelength)
        self.roughness_wavelength = tuple(self.roughness_wavelength)
        require(
            0.0 <= self.max_slope_deg <= 45.0,
            f'terrain.max_slope_deg must be in [0, 45], got {self.max_slope_deg!r}',
        )
        _check_range(self.relief_wavelength, 'terrain.relief_wavelength', 1.0)
        _check_range(self.roughness_wavelength, 'terrain.roughness_wavelength', 0.1)
        require(self.relief_modes >= 1, 'terrain.relief_modes must be >= 1')
        require(self.roughness_m >= 0 and self.micro_roughness_m >= 0, 'roughness must be >= 0')
        require(
            0.1 <= self.resolution_m <= 5.0,
            f'terrain.resolution_m must be in [0.1, 5], got {self.resolution_m!r}',
        )


@dataclass
class TreeConfig:
    """The overstorey: stems, branches and crowns.

    DBH (diameter at breast height, 1.3 m) is log-normal around ``dbh_median_m`` clipped to
    ``dbh_range``; height follows a saturating allometry towards ``height_asymptote_m`` with
    ``height_noise`` relative scatter, clipped to ``height_range``. ``foliage_density`` is leaf
    patches per cubic metre of crown; each patch is one triangle of edge ``leaf_size_m``.
    """

    density_per_ha: float = 600.0
    min_spacing_m: float = 1.2
    dbh_median_m: float = 0.3
    dbh_sigma: float = 0.45
    dbh_range: Range = (0.1, 0.8)
    height_asymptote_m: float = 30.0
    height_noise: float = 0.12
    height_range: Range = (6.0, 35.0)
    conifer_fraction: float = 0.2
    crown_base_fraction: Range = (0.45, 0.65)
    crown_radius_fraction: float = 0.18
    foliage_density: float = 3.0
    leaf_size_m: float = 0.35
    max_leaves_per_tree: int = 1500
    clumped_foliage_fraction: float = 0.6
    branches_per_tree: float = 14.0
    dead_branches_per_tree: float = 4.0
    lean_std_deg: float = 4.0
    fork_probability: float = 0.15
    stem_sides: int = 8

    def __post_init__(self) -> None:
        self.dbh_range = tuple(self.dbh_range)
        self.height_range = tuple(self.height_range)
        self.crown_base_fraction = tuple(self.crown_base_fraction)
        require(
            0.0 <= self.density_per_ha <= 5000.0,
            f'trees.density_per_ha must be in [0, 5000], got {self.density_per_ha!r}',
        )
        _check_range(self.dbh_range, 'trees.dbh_range', 0.01, 3.0)
        _check_range(self.height_range, 'trees.height_range', 1.0, 100.0)
        _check_range(self.crown_base_fraction, 'trees.crown_base_fraction', 0.0, 0.95)
        require(self.dbh_median_m > 0, 'trees.dbh_median_m must be > 0')
        require(0.0 <= self.conifer_fraction <= 1.0, 'trees.conifer_fraction must be in [0, 1]')
        require(
            0.0 <= self.clumped_foliage_fraction <= 1.0,
            'trees.clumped_foliage_fraction must be in [0, 1]',
        )
        require(0.0 <= self.fork_probability <= 1.0, 'trees.fork_probability must be in [0, 1]')
        require(self.leaf_size_m > 0, 'trees.leaf_size_m must be > 0')
        require(self.foliage_density >= 0, 'trees.foliage_density must be >= 0')
        require(self.max_leaves_per_tree >= 0, 'trees.max_leaves_per_tree must be >= 0')
        require(
            3 <= self.stem_sides <= 32,
            f'trees.stem_sides must be in [3, 32], got {self.stem_sides!r}',
        )
        require(self.min_spacing_m >= 0, 'trees.min_spacing_m must be >= 0')


@dataclass
class UnderstoryConfig:
    """Shrubs, saplings, tall grass, fallen logs and rocks (densities per hectare).

    Shrubs and grass grow in patches: a smooth random field of wavelength
    ``patch_wavelength_m`` thins them where it is low (``patchiness`` 0: uniform, 1: strongly
    patchy).
    """

    shrub_density_per_ha: float = 800.0
    shrub_height: Range = (0.5, 2.0)
    shrub_radius: Range = (0.4, 1.5)
    shrub_leaf_density: float = 25.0
    shrub_leaf_size_m: float = 0.14
    max_leaves_per_shrub: int = 500
    sapling_density_per_ha: float = 400.0
    sapling_height: Range = (1.5, 6.0)
    sapling_dbh: Range = (0.02, 0.08)
    grass_density_per_ha: float = 5000.0
    grass_height: Range = (0.3, 1.0)
    grass_blades: int = 6
    log_density_per_ha: float = 60.0
    log_length: Range = (2.0, 10.0)
    log_diameter: Range = (0.1, 0.5)
    rock_density_per_ha: float = 40.0
    rock_size: Range = (0.2, 1.2)
    patchiness: float = 0.6
    patch_wavelength_m: float = 25.0

    def __post_init__(self) -> None:
        for name in (
            'shrub_height',
            'shrub_radius',
            'sapling_height',
            'sapling_dbh',
            'grass_height',
            'log_length',
            'log_diameter',
            'rock_size',
        ):
            setattr(self, name, tuple(getattr(self, name)))
            _check_range(getattr(self, name), f'understory.{name}', 0.0, 100.0)
        for name in (
            'shrub_density_per_ha',
            'sapling_density_per_ha',
            'grass_density_per_ha',
            'log_density_per_ha',
            'rock_density_per_ha',
        ):
            value = getattr(self, name)
            require(
                0.0 <= value <= 200_000.0,
                f'understory.{name} must be in [0, 200000], got {value!r}',
            )
        require(0.0 <= self.patchiness <= 1.0, 'understory.patchiness must be in [0, 1]')
        require(self.patch_wavelength_m > 0, 'understory.patch_wavelength_m must be > 0')
        require(1 <= self.grass_blades <= 32, 'understory.grass_blades must be in [1, 32]')
        require(self.shrub_leaf_size_m > 0, 'understory.shrub_leaf_size_m must be > 0')


@dataclass
class ChangeConfig:
    """How the same world differs months later (rates per year, amplitudes relative).

    Trees are lost at ``tree_loss_per_year`` (a fraction ``fallen_fraction`` fall and lie as
    logs, the rest are removed); foliage density follows a seasonal cycle plus growth; shrubs
    grow and turn over; saplings are born; grass cover follows the seasons.
    """

    tree_loss_per_year: float = 0.04
    fallen_fraction: float = 0.5
    foliage_season_amplitude: float = 0.12
    foliage_growth_per_year: float = 0.04
    crown_growth_per_year: float = 0.04
    shrub_growth_per_year: float = 0.2
    shrub_turnover_per_year: float = 0.15
    sapling_births_per_ha_year: float = 150.0
    grass_season_amplitude: float = 0.3

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            require(value >= 0, f'change.{f.name} must be >= 0, got {value!r}')
        require(self.fallen_fraction <= 1.0, 'change.fallen_fraction must be <= 1')
        require(self.foliage_season_amplitude < 1.0, 'change.foliage_season_amplitude < 1')


@dataclass
class LidarConfig:
    """A spinning multi-beam LiDAR (defaults: Velodyne VLP-16 at 10 Hz, single return).

    Beams are spread evenly over ``[fov_min_deg, fov_max_deg]`` of elevation; one rotation has
    ``columns`` firings at equal azimuth steps. ``dropout`` is the chance a return is lost;
    ``grazing_dropout`` adds ``grazing_dropout * (1 - |cos(incidence)|)**2`` on oblique
    surfaces. ``blind_width_deg`` of azimuth centred on ``blind_center_deg`` (sensor frame,
    0 = forward, 180 = behind) is occluded by the platform. Returns nearer than ``min_range_m``
    (the platform, the operator) are dropped. An occluder fixed to the body (the operator
    carrying a handheld payload) blocks rays heading within ``occluder_width_deg`` of body
    azimuth ``occluder_azimuth_deg`` (180 = behind) below ``occluder_max_elevation_deg``.
    A leaf patch lets a ray through a gap with probability ``leaf_transmission`` (up to
    ``max_leaf_passes`` patches per ray): foliage is porous at the scale of a beam.
    """

    beams: int = 16
    fov_min_deg: float = -15.0
    fov_max_deg: float = 15.0
    columns: int = 1800
    rate_hz: float = 10.0
    max_range_m: float = 100.0
    min_range_m: float = 0.8
    range_noise_m: float = 0.03
    dropout: float = 0.02
    grazing_dropout: float = 0.3
    blind_center_deg: float = 180.0
    blind_width_deg: float = 0.0
    occluder_azimuth_deg: float = 180.0
    occluder_width_deg: float = 0.0
    occluder_max_elevation_deg: float = 0.0
    leaf_transmission: float = 0.0
    max_leaf_passes: int = 4

    def __post_init__(self) -> None:
        require(
            0.0 <= self.occluder_width_deg <= 360.0,
            f'lidar.occluder_width_deg must be in [0, 360], got {self.occluder_width_deg!r}',
        )
        require(
            0.0 <= self.leaf_transmission < 1.0,
            f'lidar.leaf_transmission must be in [0, 1), got {self.leaf_transmission!r}',
        )
        require(0 <= self.max_leaf_passes <= 16, 'lidar.max_leaf_passes must be in [0, 16]')
        require(1 <= self.beams <= 256, f'lidar.beams must be in [1, 256], got {self.beams!r}')
        require(
            -90.0 <= self.fov_min_deg <= self.fov_max_deg <= 90.0,
            f'lidar fov must satisfy -90 <= min <= max <= 90, got '
            f'({self.fov_min_deg!r}, {self.fov_max_deg!r})',
        )
        require(
            10 <= self.columns <= 10_000,
            f'lidar.columns must be in [10, 10000], got {self.columns!r}',
        )
        require(0.5 <= self.rate_hz <= 100.0, f'lidar.rate_hz out of range: {self.rate_hz!r}')
        require(
            0.0 <= self.min_range_m < self.max_range_m,
            'lidar.min_range_m must be >= 0 and < lidar.max_range_m',
        )
        require(self.range_noise_m >= 0, 'lidar.range_noise_m must be >= 0')
        require(
            0.0 <= self.dropout < 1.0, f'lidar.dropout must be in [0, 1), got {self.dropout!r}'
        )
        require(0.0 <= self.grazing_dropout <= 1.0, 'lidar.grazing_dropout must be in [0, 1]')
        require(
            0.0 <= self.blind_width_deg < 360.0,
            f'lidar.blind_width_deg must be in [0, 360), got {self.blind_width_deg!r}',
        )


@dataclass
class MountConfig:
    """Where the LiDAR sits on the platform and how the platform moves.

    The sensor is ``height_m`` above the ground, its spin axis tilted ``tilt_deg`` forward.
    The body follows the terrain's slope by ``follow_terrain`` (0: stays level, like a
    hand-held payload; 1: pitches and rolls with the ground, like wheels). Periodic motion at
    ``motion_frequency_hz`` (gait or steps): ``roll_amp_deg``/``pitch_amp_deg`` and
    ``heave_amp_m``; slow sway: ``yaw_amp_deg`` and ``wander_amp_deg`` below 0.5 Hz.
    ``spin_rate_hz`` > 0 turns the tilted sensor about the body's vertical axis on a motor,
    as on the Wild-Places handheld payload (its VLP-16 sits at 45 degrees on a motor turning
    at about 0.5 Hz, which is what gives its submaps their all-round coverage).
    """

    platform: Literal['handheld', 'quadruped', 'wheeled'] = 'handheld'
    height_m: float = 1.5
    tilt_deg: float = 45.0
    follow_terrain: float = 0.0
    motion_frequency_hz: float = 1.8
    roll_amp_deg: float = 3.0
    pitch_amp_deg: float = 2.0
    yaw_amp_deg: float = 4.0
    wander_amp_deg: float = 2.0
    heave_amp_m: float = 0.02
    spin_rate_hz: float = 0.0

    def __post_init__(self) -> None:
        require(0.0 <= self.spin_rate_hz <= 10.0, 'mount.spin_rate_hz must be in [0, 10]')
        require(0.05 <= self.height_m <= 10.0, f'mount.height_m out of range: {self.height_m!r}')
        require(-90.0 <= self.tilt_deg <= 90.0, f'mount.tilt_deg out of range: {self.tilt_deg!r}')
        require(0.0 <= self.follow_terrain <= 1.0, 'mount.follow_terrain must be in [0, 1]')
        require(self.motion_frequency_hz > 0, 'mount.motion_frequency_hz must be > 0')
        for name in ('roll_amp_deg', 'pitch_amp_deg', 'yaw_amp_deg', 'wander_amp_deg'):
            value = getattr(self, name)
            require(0.0 <= value <= 30.0, f'mount.{name} must be in [0, 30], got {value!r}')
        require(0.0 <= self.heave_amp_m <= 0.5, 'mount.heave_amp_m must be in [0, 0.5]')


@dataclass
class RouteConfig:
    """Generated routes: a shape traversed in laps, sized to the requested submap count.

    ``shape``: 'triangle' (laps forward, forward, reverse, like the ANYmal dataset), 'loop'
    (an irregular closed loop: forward, forward, reverse), 'figure_eight' (forward, reverse)
    or 'out_and_back' (a winding trail walked there and back). ``plan`` says what sequence
    ``i`` does (cycled): 'base' (the shape), 'reverse' (the same route the other way round),
    'alternative' (another route of the same kind through overlapping ground). The route keeps
    ``clearance_m`` from stems, shrubs and rocks.
    """

    shape: Literal['triangle', 'loop', 'figure_eight', 'out_and_back'] = 'loop'
    plan: tuple[str, ...] = ('base', 'reverse', 'alternative', 'base')
    speed_mps: float = 1.0
    speed_variation: float = 0.1
    min_extent_m: float = 24.0
    max_extent_m: float = 160.0
    corner_radius_m: float = 3.0
    clearance_m: float = 0.7

    def __post_init__(self) -> None:
        self.plan = tuple(self.plan)
        require(
            len(self.plan) >= 1
            and all(item in ('base', 'reverse', 'alternative') for item in self.plan),
            f"route.plan items must be 'base', 'reverse' or 'alternative', got {self.plan!r}",
        )
        require(
            0.1 <= self.speed_mps <= 5.0,
            f'route.speed_mps must be in [0.1, 5]: {self.speed_mps!r}',
        )
        require(0.0 <= self.speed_variation < 0.8, 'route.speed_variation must be in [0, 0.8)')
        require(
            5.0 <= self.min_extent_m <= self.max_extent_m,
            'route extents must satisfy 5 <= min_extent_m <= max_extent_m',
        )
        require(self.corner_radius_m >= 0, 'route.corner_radius_m must be >= 0')
        require(self.clearance_m >= 0, 'route.clearance_m must be >= 0')


@dataclass
class SubmapConfig:
    """Submaps as the paper's supplement describes them.

    The scans of a ``window_s`` window, accumulated in the frame of the middle (key) scan, a
    keyframe every ``keyframe_spacing_m`` of travel (snapped to scan times), cropped to
    ``crop_radius_m`` horizontally, optionally voxel-downsampled (``voxel_size_m`` > 0, one
    centroid per voxel). Odometry drift (``drift_mps`` translation and ``drift_yaw_dps`` yaw
    rate errors, drawn per submap) smears the accumulation like a real odometry would.
    The submap frame is level (z up) at the key scan's sensor origin, x along its heading.
    """

    window_s: float = 1.0
    keyframe_spacing_m: float = 0.5
    crop_radius_m: float = 30.0
    voxel_size_m: float = 0.0
    drift_mps: float = 0.0
    drift_yaw_dps: float = 0.0

    def __post_init__(self) -> None:
        require(0.0 < self.window_s <= 10.0, f'submap.window_s out of range: {self.window_s!r}')
        require(self.keyframe_spacing_m > 0, 'submap.keyframe_spacing_m must be > 0')
        require(
            1.0 <= self.crop_radius_m <= 100.0,
            f'submap.crop_radius_m must be in [1, 100], got {self.crop_radius_m!r}',
        )
        require(self.voxel_size_m >= 0, 'submap.voxel_size_m must be >= 0')
        require(self.drift_mps >= 0 and self.drift_yaw_dps >= 0, 'submap drift must be >= 0')


@dataclass
class SceneConfig:
    """How geometry is cut into tiles and ray-casting scenes are reused.

    A scene holds the tiles within crop radius + ``reuse_distance_m`` + a window margin of its
    centre and is reused while the sensor stays within ``reuse_distance_m`` of it. Up to
    ``cache_tiles`` tile meshes are kept.
    """

    tile_size_m: float = 16.0
    reuse_distance_m: float = 12.0
    cache_tiles: int = 160
    scans_per_cast: int = 10

    def __post_init__(self) -> None:
        require(
            4.0 <= self.tile_size_m <= 100.0,
            f'scene.tile_size_m must be in [4, 100], got {self.tile_size_m!r}',
        )
        require(self.reuse_distance_m >= 0.5, 'scene.reuse_distance_m must be >= 0.5')
        require(self.cache_tiles >= 16, 'scene.cache_tiles must be >= 16')
        require(self.scans_per_cast >= 1, 'scene.scans_per_cast must be >= 1')


@dataclass
class SimConfig:
    """One simulated environment: the world, its change over time, the platform, the routes.

    Sequence ``i`` of the environment scans the same world at ``months[i]`` months (beyond
    the list: 8 more months per sequence).
    """

    name: str = 'venman'
    terrain: TerrainConfig = field(default_factory=TerrainConfig)
    trees: TreeConfig = field(default_factory=TreeConfig)
    understory: UnderstoryConfig = field(default_factory=UnderstoryConfig)
    change: ChangeConfig = field(default_factory=ChangeConfig)
    lidar: LidarConfig = field(default_factory=LidarConfig)
    mount: MountConfig = field(default_factory=MountConfig)
    route: RouteConfig = field(default_factory=RouteConfig)
    submap: SubmapConfig = field(default_factory=SubmapConfig)
    scene: SceneConfig = field(default_factory=SceneConfig)
    months: tuple[float, ...] = (0.0, 6.0, 14.0)

    def __post_init__(self) -> None:
        self.months = tuple(float(m) for m in self.months)
        require(
            len(self.months) >= 1 and all(m >= 0 for m in self.months),
            f'months must be a non-empty list of values >= 0, got {self.months!r}',
        )
        require(
            self.name.replace('_', '').replace('-', '').isalnum(),
            f'name must be a plain identifier (it names a folder), got {self.name!r}',
        )

    def month_of(self, sequence: int) -> float:
        """Months after the first visit at which sequence ``sequence`` (0-based) is scanned."""
        if sequence < len(self.months):
            return self.months[sequence]
        return self.months[-1] + 8.0 * (sequence - len(self.months) + 1)


# ---------------------------------------------------------------------------------------------
# presets

HANDHELD = MountConfig(
    platform='handheld',
    height_m=1.5,
    tilt_deg=45.0,
    follow_terrain=0.0,
    motion_frequency_hz=1.8,
    roll_amp_deg=3.0,
    pitch_amp_deg=2.5,
    yaw_amp_deg=5.0,
    wander_amp_deg=2.0,
    heave_amp_m=0.025,
    spin_rate_hz=0.5,
)
QUADRUPED = MountConfig(
    platform='quadruped',
    height_m=0.7,
    tilt_deg=0.0,
    follow_terrain=0.8,
    motion_frequency_hz=1.6,
    roll_amp_deg=2.5,
    pitch_amp_deg=2.0,
    yaw_amp_deg=1.5,
    wander_amp_deg=1.0,
    heave_amp_m=0.015,
)
WHEELED = MountConfig(
    platform='wheeled',
    height_m=1.16,
    tilt_deg=0.0,
    follow_terrain=1.0,
    motion_frequency_hz=4.0,
    roll_amp_deg=0.4,
    pitch_amp_deg=0.4,
    yaw_amp_deg=0.3,
    wander_amp_deg=0.3,
    heave_amp_m=0.005,
)


def _handheld_lidar() -> LidarConfig:
    # the operator's body blocks rays heading down and back; returns within 1.5 m are the
    # operator and the payload's handle
    return LidarConfig(
        min_range_m=1.5,
        occluder_width_deg=140.0,
        occluder_max_elevation_deg=-5.0,
        leaf_transmission=0.5,
    )


def _venman() -> SimConfig:
    return SimConfig(
        name='venman',
        terrain=TerrainConfig(max_slope_deg=15.0),
        trees=TreeConfig(
            density_per_ha=750.0,
            dbh_median_m=0.28,
            height_asymptote_m=33.0,
            height_range=(8.0, 35.0),
            conifer_fraction=0.05,
            crown_base_fraction=(0.5, 0.7),
            crown_radius_fraction=0.17,
            foliage_density=2.5,
            branches_per_tree=12.0,
            dead_branches_per_tree=3.0,
        ),
        understory=UnderstoryConfig(
            shrub_density_per_ha=700.0,
            shrub_height=(0.4, 1.6),
            shrub_radius=(0.4, 1.2),
            sapling_density_per_ha=500.0,
            sapling_height=(1.5, 6.0),
            grass_density_per_ha=6000.0,
            grass_height=(0.3, 0.9),
            log_density_per_ha=70.0,
            rock_density_per_ha=40.0,
        ),
        lidar=_handheld_lidar(),
        mount=dataclasses.replace(HANDHELD),
        route=RouteConfig(shape='loop'),
    )


def _karawatha() -> SimConfig:
    return SimConfig(
        name='karawatha',
        terrain=TerrainConfig(max_slope_deg=12.0),
        trees=TreeConfig(
            density_per_ha=1100.0,
            min_spacing_m=1.0,
            dbh_median_m=0.22,
            height_asymptote_m=22.0,
            height_range=(6.0, 28.0),
            conifer_fraction=0.05,
            crown_base_fraction=(0.3, 0.5),
            crown_radius_fraction=0.2,
            foliage_density=3.0,
            branches_per_tree=12.0,
            dead_branches_per_tree=5.0,
        ),
        understory=UnderstoryConfig(
            shrub_density_per_ha=6000.0,
            shrub_height=(1.0, 4.0),
            shrub_radius=(0.4, 1.5),
            shrub_leaf_density=8.0,
            shrub_leaf_size_m=0.2,
            sapling_density_per_ha=7000.0,
            sapling_height=(2.0, 8.0),
            grass_density_per_ha=9000.0,
            grass_height=(0.2, 0.6),
            log_density_per_ha=110.0,
            rock_density_per_ha=60.0,
            patchiness=0.5,
        ),
        lidar=_handheld_lidar(),
        mount=dataclasses.replace(HANDHELD),
        route=RouteConfig(shape='figure_eight'),
    )


def _anymal() -> SimConfig:
    return SimConfig(
        name='anymal',
        terrain=TerrainConfig(max_slope_deg=25.0, roughness_m=0.1),
        trees=TreeConfig(
            density_per_ha=550.0,
            dbh_median_m=0.32,
            height_asymptote_m=27.0,
            height_range=(6.0, 32.0),
            conifer_fraction=0.6,
            crown_base_fraction=(0.3, 0.5),
            crown_radius_fraction=0.16,
            foliage_density=3.0,
            leaf_size_m=0.3,
            branches_per_tree=16.0,
            dead_branches_per_tree=8.0,
        ),
        understory=UnderstoryConfig(
            shrub_density_per_ha=3000.0,
            shrub_height=(0.3, 1.4),
            shrub_radius=(0.3, 1.0),
            shrub_leaf_density=30.0,
            sapling_density_per_ha=900.0,
            sapling_height=(1.0, 4.0),
            grass_density_per_ha=20000.0,
            grass_height=(0.2, 0.8),
            log_density_per_ha=90.0,
            rock_density_per_ha=120.0,
        ),
        lidar=LidarConfig(min_range_m=0.5, blind_center_deg=180.0, blind_width_deg=120.0),
        mount=dataclasses.replace(QUADRUPED),
        route=RouteConfig(shape='triangle', speed_mps=1.0, corner_radius_m=2.5),
    )


def _botanic() -> SimConfig:
    return SimConfig(
        name='botanic',
        terrain=TerrainConfig(max_slope_deg=6.0, roughness_m=0.03, micro_roughness_m=0.01),
        trees=TreeConfig(
            density_per_ha=220.0,
            min_spacing_m=3.0,
            dbh_median_m=0.3,
            height_asymptote_m=15.0,
            height_range=(6.0, 20.0),
            conifer_fraction=0.3,
            crown_base_fraction=(0.2, 0.4),
            crown_radius_fraction=0.3,
            foliage_density=3.0,
            branches_per_tree=14.0,
            dead_branches_per_tree=1.0,
            fork_probability=0.3,
        ),
        understory=UnderstoryConfig(
            shrub_density_per_ha=350.0,
            shrub_height=(0.5, 2.0),
            shrub_radius=(0.5, 1.8),
            sapling_density_per_ha=60.0,
            grass_density_per_ha=1500.0,
            grass_height=(0.1, 0.4),
            log_density_per_ha=4.0,
            rock_density_per_ha=15.0,
            patchiness=0.8,
        ),
        change=ChangeConfig(tree_loss_per_year=0.02, sapling_births_per_ha_year=20.0),
        lidar=LidarConfig(min_range_m=0.6),
        mount=dataclasses.replace(WHEELED),
        route=RouteConfig(shape='loop', clearance_m=1.2),
    )


PRESETS = {
    'venman': _venman,
    'karawatha': _karawatha,
    'anymal': _anymal,
    'botanic': _botanic,
}


def preset(name: str) -> SimConfig:
    """A fresh :class:`SimConfig` for preset ``name`` (venman, karawatha, anymal, botanic)."""
    try:
        factory = PRESETS[name]
    except KeyError:
        raise BadConfig(f'unknown simulator preset {name!r}; known: {sorted(PRESETS)}') from None
    return factory()


__all__ = [
    'PRESETS',
    'ChangeConfig',
    'LidarConfig',
    'MountConfig',
    'RouteConfig',
    'SceneConfig',
    'SimConfig',
    'SubmapConfig',
    'TerrainConfig',
    'TreeConfig',
    'UnderstoryConfig',
    'preset',
]
