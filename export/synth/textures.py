"""Procedural textures (no photos available): wood, checker, stripes, noise, tiles, marble, dots,
and plaid, cells, rings (the families the ``novel`` profile holds out from training).

Textures are sRGB float images in [0, 1], (size, size, 3); the renderer converts them to linear.
Each one is a pure function of its generator, so a scene's textures follow from its seed.
"""

from __future__ import annotations

from collections.abc import Callable

import cv2
import numpy as np


def fractal_noise(rng: np.random.Generator, size: int, octaves: int = 5, base: int = 4) -> np.ndarray:
    """Sum of bicubically upsampled random grids, octave k at resolution base * 2^k; in [0, 1]."""
    out = np.zeros((size, size), np.float32)
    amp, total = 1.0, 0.0
    for k in range(octaves):
        n = base * 2**k
        grid = rng.random((n, n)).astype(np.float32)
        out += amp * cv2.resize(grid, (size, size), interpolation=cv2.INTER_CUBIC)
        total += amp
        amp *= 0.5
    out /= total
    return (out - out.min()) / max(float(out.max() - out.min()), 1e-6)


def palette(rng: np.random.Generator, k: int, saturation: float = 0.6) -> np.ndarray:
    """k random sRGB colours (k, 3) in [0, 1], saturation at most ``saturation``."""
    hsv = np.stack([rng.uniform(0, 180, k), rng.uniform(0, 255 * saturation, k),
                    rng.uniform(40, 250, k)], 1).astype(np.uint8)[None]
    return cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)[0].astype(np.float32) / 255.0


def _blend(t: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return a * (1 - t[..., None]) + b * t[..., None]


def _coords(size: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Pixel coordinates in [0, 1), rotated by a random angle."""
    y, x = np.mgrid[:size, :size].astype(np.float32) / size
    a = rng.uniform(0, np.pi)
    return x * np.cos(a) - y * np.sin(a), x * np.sin(a) + y * np.cos(a)


def wood(rng: np.random.Generator, size: int) -> np.ndarray:
    x, y = _coords(size, rng)
    n = fractal_noise(rng, size)
    rings = np.sin(2 * np.pi * (rng.uniform(8, 30) * (y + 0.05 * x**2) + rng.uniform(1, 4) * n)) * 0.5 + 0.5
    base = np.array([rng.uniform(0.35, 0.7), rng.uniform(0.2, 0.45), rng.uniform(0.08, 0.25)], np.float32)
    return _blend(rings**2, base, base * rng.uniform(0.45, 0.7))


def checker(rng: np.random.Generator, size: int) -> np.ndarray:
    x, y = _coords(size, rng)
    f = rng.uniform(4, 20)
    t = ((np.floor(x * f) + np.floor(y * f)) % 2).astype(np.float32)
    c = palette(rng, 2)
    return _blend(t, c[0], c[1])


def stripes(rng: np.random.Generator, size: int) -> np.ndarray:
    x, _ = _coords(size, rng)
    k = int(rng.integers(2, 5))
    idx = np.floor(x * rng.uniform(5, 40)).astype(int) % k
    return palette(rng, k)[idx]


def noise(rng: np.random.Generator, size: int) -> np.ndarray:
    c = palette(rng, 2)
    return _blend(fractal_noise(rng, size, base=int(rng.integers(2, 8))), c[0], c[1])


def tiles(rng: np.random.Generator, size: int) -> np.ndarray:
    x, y = _coords(size, rng)
    f, grout = rng.uniform(3, 12), rng.uniform(0.03, 0.1)
    fx, fy = (x * f) % 1.0, (y * f) % 1.0
    line = ((fx < grout) | (fy < grout)).astype(np.float32)
    c = palette(rng, 2, saturation=0.4)
    tile = _blend(0.3 * fractal_noise(rng, size), c[0], c[0] * 0.8)
    return tile * (1 - line[..., None]) + c[1] * line[..., None]


def marble(rng: np.random.Generator, size: int) -> np.ndarray:
    x, y = _coords(size, rng)
    n = fractal_noise(rng, size, octaves=6)
    veins = np.abs(np.sin(2 * np.pi * (rng.uniform(2, 6) * x + rng.uniform(2, 6) * n))) ** 0.3
    c = palette(rng, 2, saturation=0.25)
    return _blend(veins, c[1] * 0.5, np.maximum(c[0], 0.7))


def dots(rng: np.random.Generator, size: int) -> np.ndarray:
    x, y = _coords(size, rng)
    f = rng.uniform(5, 25)
    d = np.hypot((x * f) % 1.0 - 0.5, (y * f) % 1.0 - 0.5)
    c = palette(rng, 2)
    return _blend((d < rng.uniform(0.15, 0.4)).astype(np.float32), c[0], c[1])


def plaid(rng: np.random.Generator, size: int) -> np.ndarray:
    """Two crossing sets of semi-transparent bands (tartan-like)."""
    x, y = _coords(size, rng)
    c = palette(rng, 3)
    bx = (np.sin(2 * np.pi * x * rng.uniform(4, 16)) > rng.uniform(-0.3, 0.5)).astype(np.float32)
    by = (np.sin(2 * np.pi * y * rng.uniform(4, 16)) > rng.uniform(-0.3, 0.5)).astype(np.float32)
    return _blend(0.5 * by, _blend(0.6 * bx, c[0], c[1]), c[2])


def cells(rng: np.random.Generator, size: int) -> np.ndarray:
    """Voronoi cells of random colours with dark borders (pebbles, crackle)."""
    n = int(rng.integers(12, 60))
    seeds = rng.random((n, 2)).astype(np.float32)
    y, x = np.mgrid[:size, :size].astype(np.float32) / size
    first = np.full((size, size), np.inf, np.float32)
    second = first.copy()
    nearest = np.zeros((size, size), np.int64)
    for k, (sx, sy) in enumerate(seeds):
        # toroidal distances keep the texture seamless when it repeats over the table
        dx, dy = np.abs(x - sx), np.abs(y - sy)
        d = np.hypot(np.minimum(dx, 1 - dx), np.minimum(dy, 1 - dy))
        closer = d < first
        second = np.where(closer, first, np.minimum(second, d))
        nearest = np.where(closer, k, nearest)
        first = np.where(closer, d, first)
    colours = palette(rng, n, saturation=0.5)
    img = colours[nearest]
    edge = np.clip((second - first) * size / rng.uniform(2, 6), 0, 1)
    return img * (0.35 + 0.65 * edge[..., None])


def rings(rng: np.random.Generator, size: int) -> np.ndarray:
    """Concentric rings around a random centre (place mats, turned wood)."""
    y, x = np.mgrid[:size, :size].astype(np.float32) / size
    cx, cy = rng.random(2)
    r = np.hypot(x - cx, y - cy)
    t = np.sin(2 * np.pi * r * rng.uniform(6, 30) + 2 * fractal_noise(rng, size, octaves=3)) * 0.5 + 0.5
    c = palette(rng, 2)
    return _blend(t, c[0], c[1])


_MAKERS: dict[str, Callable[[np.random.Generator, int], np.ndarray]] = {
    "wood": wood, "checker": checker, "stripes": stripes, "noise": noise,
    "tiles": tiles, "marble": marble, "dots": dots, "plaid": plaid, "cells": cells, "rings": rings,
}
FAMILIES = tuple(_MAKERS)
TRAIN_FAMILIES = FAMILIES[:7]  # the original seven; plaid, cells and rings are the held-out ones


def make_texture(rng: np.random.Generator, size: int = 512, family: str | None = None,
                 families: tuple[str, ...] = TRAIN_FAMILIES) -> np.ndarray:
    """A random texture of the given family or of one drawn from ``families`` (default: the
    seven training families): sRGB float32 (size, size, 3) in [0, 1].

    A faint fractal shading is multiplied in so that no texture is perfectly flat.
    """
    family = family or families[int(rng.integers(len(families)))]
    img = _MAKERS[family](rng, size)
    shade = 0.85 + 0.15 * fractal_noise(rng, size, octaves=4, base=2)
    return np.clip(img * shade[..., None], 0.0, 1.0).astype(np.float32)


def srgb_to_linear(img: np.ndarray) -> np.ndarray:
    """IEC 61966-2-1 decoding of sRGB values in [0, 1]."""
    return np.where(img <= 0.04045, img / 12.92, ((img + 0.055) / 1.055) ** 2.4).astype(np.float32)


def linear_to_srgb(img: np.ndarray) -> np.ndarray:
    """IEC 61966-2-1 encoding of linear values (clipped to [0, 1])."""
    x = np.clip(img, 0.0, 1.0)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * x ** (1 / 2.4) - 0.055).astype(np.float32)
