"""Yaw invariance of a trained model: descriptors of a submap and of its z-rotated copy.

The submap's points are rotated about the sensor's z axis (the real thing, not a rotated
image), preprocessed and rasterised again, and described; the score is the cosine similarity
to the unrotated submap's descriptor, averaged over rotations and submaps. The training
issue asks for a mean of >= 0.97.

``python -m forestlpr_ros.training.yaw --checkpoint FILE --dataset DIR [--count 8]
[--angles 8] [--json]``
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path
from typing import Any

import numpy as np

from forestlpr_ros.errors import BadDataset
from forestlpr_ros.training import tool


def rotate_z(points: np.ndarray, angle: float) -> np.ndarray:
    """(N, 3) points rotated by ``angle`` radians about z through the origin (the sensor)."""
    c, s = math.cos(angle), math.sin(angle)
    rotation = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], np.float32)
    return (points @ rotation.T).astype(np.float32)


def yaw_invariance(
    checkpoint: str | Path | None,
    clouds: list[np.ndarray],
    angles: np.ndarray,
) -> dict[str, Any]:
    """Mean cosine similarity of descriptors under z-rotations ``angles`` (K,) radians.

    clouds: submaps (N_i, 3) float32 in their own frame. Returns ``{'mean_cosine', 'min_cosine',
    'per_angle': {deg: mean}, 'submaps', 'angles'}``.
    """
    import torch

    from forestlpr_ros.frontend import Frontend
    from forestlpr_ros.model.checkpoint import default_checkpoint_path, load_checkpoint

    loaded = load_checkpoint(checkpoint or default_checkpoint_path())
    model, config = loaded.model.eval(), loaded.config
    frontend = Frontend(config)

    @torch.inference_mode()
    def describe(points: np.ndarray) -> np.ndarray:
        slices = frontend.slices(points)
        return model(torch.from_numpy(np.asarray(slices, np.float32))[None])[0].numpy()

    cosines = np.zeros((len(clouds), angles.size))
    for i, cloud in enumerate(clouds):
        reference = describe(cloud)
        for j, angle in enumerate(angles):
            cosines[i, j] = float(describe(rotate_z(cloud, float(angle))) @ reference)
    return {
        'mean_cosine': float(cosines.mean()),
        'min_cosine': float(cosines.min()),
        'per_angle': {
            f'{math.degrees(a):.0f}': float(c) for a, c in zip(angles, cosines.mean(axis=0))
        },
        'submaps': len(clouds),
        'angles': int(angles.size),
    }


def main(argv: list[str] | None = None) -> int:
    from forestlpr_ros.io.dataset import find_sequences, load_sequence

    parser = argparse.ArgumentParser(
        prog='python -m forestlpr_ros.training.yaw', description=__doc__.splitlines()[0]
    )
    parser.add_argument('--checkpoint', default=None, help='default: the shipped weights')
    parser.add_argument('--dataset', required=True, help='Wild-Places-layout folder')
    parser.add_argument('--count', type=int, default=8, help='submaps, spread over sequences')
    parser.add_argument('--angles', type=int, default=8, help='rotations, evenly over 360 deg')
    parser.add_argument('--json', action='store_true')
    args = parser.parse_args(argv)

    def measure() -> dict[str, Any]:
        sequences = [load_sequence(info) for info in find_sequences(args.dataset)]
        if not sequences:
            raise BadDataset(f'no sequences under {args.dataset!r}')
        per_sequence = max(1, math.ceil(args.count / len(sequences)))
        clouds = []
        for sequence in sequences:
            for index in np.linspace(0, len(sequence) - 1, per_sequence).astype(int):
                if len(clouds) < args.count:
                    clouds.append(sequence.load_points(int(index)))
        angles = 2 * math.pi * np.arange(1, args.angles + 1) / (args.angles + 1)
        return yaw_invariance(args.checkpoint, clouds, angles)

    def report(result: dict[str, Any]) -> None:
        print(
            f'yaw invariance: mean cosine {result["mean_cosine"]:.4f} (min '
            f'{result["min_cosine"]:.4f}) over {result["submaps"]} submaps x '
            f'{result["angles"]} rotations; per angle {result["per_angle"]}'
        )

    return tool.run_tool(measure, tool.print_result if args.json else report)


if __name__ == '__main__':
    sys.exit(main())
