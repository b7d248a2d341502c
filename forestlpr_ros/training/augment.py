"""Augmentation in BEV space: free variety for a model that sees only BEV images.

Every image of a step gets its own seed in the step's plan, so the augmentation depends only
on ``(seed, stage, step)`` like the rest of the plan (a resumed or a distributed run draws
the same), whichever process loads the batch.

What each one imitates (``TrainingConfig`` fields; all off in the paper's recipe):

- ``rotation_augmentation``: another heading through the same place (z-rotation about the
  sensor, the centre of the grid).
- ``shift_m``: another position within the range of positives (the image translated by up to
  ``shift_m`` metres in a uniformly random direction).
- ``occlusion_probability`` / ``occlusion_deg``: a sector the sensor cannot see (the ANYmal
  blind sector, people walking by, the robot's own body) blanked about the sensor.
- ``density_dropout`` / ``density_noise``: fewer returns (foliage, range, a sparser scan):
  occupied cells dropped, the rest scaled by ``1 + N(0, density_noise)``.
- ``slice_jitter``: a height normalisation a little off: each height slice blended with its
  upper (or lower) neighbour by a fraction up to ``slice_jitter`` of a slice.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from forestlpr_ros.model.network import transform_images
from forestlpr_ros.training.config import TrainingConfig


def random_moves(
    rng: np.random.Generator,
    count: int,
    shift_m: float,
    half_width_m: float,
    along: str = 'any',
) -> np.ndarray:
    """(count, 2) float32 moves in ``transform_images`` units (half the BEV's width): each a
    uniform draw over the disc of radius ``shift_m`` metres (radius first, then heading);
    ``along='heading'``: the same lengths along the sensor's x axis (the image rows), ahead
    or behind at random (one more draw)."""
    radius = shift_m * np.sqrt(rng.random(count)) / half_width_m
    heading = rng.uniform(-math.pi, math.pi, count)
    if along == 'heading':
        sign = np.where(rng.random(count) < 0.5, -1.0, 1.0)
        return np.stack([np.zeros(count), sign * radius], axis=1).astype(np.float32)
    return np.stack([radius * np.cos(heading), radius * np.sin(heading)], axis=1).astype(
        np.float32
    )


def _sector_mask(grid: int, centre: float, width: float) -> np.ndarray:
    """(G, G) bool: the cells whose bearing from the grid centre lies within ``width`` / 2
    radians of ``centre``."""
    coords = np.arange(grid, dtype=np.float32) - (grid - 1) / 2.0
    bearing = np.arctan2(coords[:, None], coords[None, :])
    difference = np.angle(np.exp(1j * (bearing - centre)))
    return np.abs(difference) <= width / 2.0


def degrade(image: np.ndarray, rng: np.random.Generator, config: TrainingConfig) -> np.ndarray:
    """One image (C, G, G) float32 in [0, 1] -> its occluded, thinned, jittered copy."""
    out = image.copy()
    channels, grid = out.shape[0], out.shape[-1]
    if config.slice_jitter and channels > 1:
        fraction = rng.uniform(-config.slice_jitter, config.slice_jitter)
        step = 1 if fraction > 0 else -1
        neighbour = np.clip(np.arange(channels) + step, 0, channels - 1)
        out = (1.0 - abs(fraction)) * out + abs(fraction) * out[neighbour]
    if config.occlusion_probability and rng.random() < config.occlusion_probability:
        centre = rng.uniform(-math.pi, math.pi)
        out[:, _sector_mask(grid, centre, math.radians(config.occlusion_deg))] = 0.0
    if config.density_dropout:
        out[rng.random(out.shape) < config.density_dropout] = 0.0
    if config.density_noise:
        out *= 1.0 + config.density_noise * rng.standard_normal(out.shape).astype(np.float32)
    return np.clip(out, 0.0, 1.0, out=out).astype(np.float32, copy=False)


def augment_batch(
    images: np.ndarray,
    angles: np.ndarray,
    seeds: np.ndarray,
    config: TrainingConfig,
    cell_m: float,
) -> torch.Tensor:
    """Images (M, C, G, G) float32, angles (M,), seeds (M,) -> augmented (M, C, G, G) tensor.

    ``cell_m`` is the BEV resolution (metres per cell), which turns ``shift_m`` into cells.
    """
    shifts = None
    if config.augments:
        out = np.empty_like(images)
        shift = np.zeros((images.shape[0], 2), np.float32)
        half_width_m = images.shape[-1] * cell_m / 2.0
        for i, seed in enumerate(seeds):
            rng = np.random.default_rng(int(seed))
            if config.shift_m:
                shift[i] = random_moves(rng, 1, config.shift_m, half_width_m)[0]
            out[i] = degrade(images[i], rng, config)
        images = out
        shifts = torch.from_numpy(shift) if config.shift_m else None
    tensor = torch.from_numpy(np.ascontiguousarray(images, np.float32))
    rotation = torch.from_numpy(angles.astype(np.float32))
    if torch.any(rotation != 0) or shifts is not None:
        tensor = transform_images(tensor, rotation, shifts).clamp_(0.0, 1.0)
    return tensor
