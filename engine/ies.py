"""IES photometric profiles (IESNA LM-63): a light's intensity by direction, as Cycles'
IES Texture node gives it. Pure numpy.

What Cycles does (intern/cycles/util/ies.cpp, kernel/svm/ies.h, read for the
conventions; checked against Cycles' bakes by tests/test_ies.py):

- The table's candela values times the candela multiplier, the ballast factor and the
  ballast-lamp factor, times 4 pi / 177.83 (candela to the watts Cycles' Strength reads,
  at D65's luminous efficacy). Not normalised: a 1,000 cd profile multiplies its light's
  Strength by ~70.
- Types C and B (A is refused, as in Cycles); half and quarter tables mirrored to the
  full circle, vertical angles from 0 (the nadir) to at most 180 degrees.
- The node's output for a unit direction w in the light's own frame: vertical angle
  acos(-w_z) (0 straight down the light's -Z), horizontal angle atan2(w_x, w_y) + pi;
  Catmull-Rom cubic interpolation over both angles, 0 outside the table, never
  negative.

The profile travels as ``Profile`` (tuples, hashable: it is part of ``lights.Light``).
``sampler`` gives a light's photon directions in proportion to the profile.
"""
import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

# 4 pi / 177.83: Cycles' candela-to-watt factor (D65's luminous efficacy 177.83 lm/W).
CANDELA_TO_WATT = 4 * math.pi / 177.83
_EPS = 1e-7


class IESError(ValueError):
    """A profile the bake (and Cycles) cannot read; the message says what is wrong."""


class Profile(NamedTuple):
    """v_angles (V,), h_angles (H,) in radians (0 .. pi, 0 .. 2 pi after mirroring),
    values (H, V): the node's output (tuples: hashable, and a NamedTuple so that
    ``dataclasses.asdict`` of a light keeps it one)."""
    v_angles: tuple
    h_angles: tuple
    values: tuple

    def arrays(self):
        return (np.asarray(self.v_angles, np.float64), np.asarray(self.h_angles, np.float64),
                np.asarray(self.values, np.float64))

    def scaled(self, factor):
        return Profile(self.v_angles, self.h_angles,
                       tuple(tuple(float(v) * factor for v in row) for row in self.values))


def _numbers(text):
    """The numbers after the TILT line, the tilt block skipped (Cycles' parser)."""
    text = text.replace(",", " ").replace("\r\n", "\n").replace("\r", "\n")
    at = text.find("\nTILT=")
    if at < 0:
        if text.startswith("TILT="):
            at = 0
            text = "\n" + text
        else:
            raise IESError("no TILT= line (not an IES LM-63 profile)")
    rest = text[at + 1:]
    line, _, body = rest.partition("\n")
    words = body.split()
    try:
        numbers = [float(w) for w in words]
    except ValueError as exc:
        raise IESError(f"a value after the TILT line is not a number ({exc})") from None
    if line.strip().upper().startswith("TILT=INCLUDE"):
        # lamp-to-luminaire geometry, the count of tilt angles, the angles, the factors
        if len(numbers) < 2:
            raise IESError("the TILT=INCLUDE block is cut short")
        count = int(numbers[1])
        numbers = numbers[2 + 2 * count:]
    return numbers


def parse(text):
    """The Profile of an IES file's text. Raises IESError where Cycles would read none."""
    numbers = _numbers(text)
    if len(numbers) < 13:
        raise IESError("the profile's header is cut short")
    factor = numbers[2]
    v_num, h_num, kind = int(numbers[3]), int(numbers[4]), int(numbers[5])
    factor *= numbers[10] * numbers[11] * CANDELA_TO_WATT
    if kind not in (1, 2):
        raise IESError(f"photometric type {kind} is not read (types C = 1 and B = 2 are, "
                       "as in Cycles)")
    if v_num < 1 or h_num < 1:
        raise IESError("the profile has no angles")
    body = numbers[13:]
    if len(body) < v_num + h_num + v_num * h_num:
        raise IESError(f"the profile holds {len(body)} values where its header promises "
                       f"{v_num + h_num + v_num * h_num}")
    v = np.array(body[:v_num])
    h = np.array(body[v_num:v_num + h_num])
    values = np.array(body[v_num + h_num:v_num + h_num + v_num * h_num]).reshape(h_num, v_num)
    values = values * factor
    if kind == 1:
        v, h, values = _type_c(v, h, values)
    else:
        v, h, values = _type_b(v, h, values)
    v, h = np.radians(v), np.radians(h)
    return Profile(tuple(map(float, v)), tuple(map(float, h)),
                   tuple(tuple(map(float, row)) for row in values))


def _mirror_h(h, values, about):
    """Append the mirror image of the horizontal table about ``about`` degrees."""
    return (np.concatenate([h, 2 * about - h[-2::-1]]),
            np.concatenate([values, values[-2::-1]], axis=0))


def _type_c(v, h, values):
    if h[0] == 90.0:
        h = h - 90.0  # stored from 90 to 270 degrees
    if h[0] != 0.0:
        raise IESError(f"type C horizontal angles start at {h[0]:g} degrees (0 or 90 are read)")
    if len(h) == 1:
        h, values = np.array([0.0, 360.0]), np.concatenate([values, values])
    if h[-1] == 90.0:
        h, values = _mirror_h(h, values, 90.0)
    if h[-1] == 180.0:
        h, values = _mirror_h(h, values, 180.0)
    if h[-1] != 360.0:
        last, first, gap = h[-1] - h[-2], h[1] - h[0], 360.0 - h[-1]
        if last == gap or first == gap:
            h, values = np.append(h, 360.0), np.concatenate([values, values[:1]])
        else:
            raise IESError(f"type C horizontal angles end at {h[-1]:g} degrees")
    if v[0] == 90.0:
        if v[-1] != 180.0:
            raise IESError("type C vertical angles from 90 degrees must end at 180")
        v = 180.0 - v  # flipped to start at 0 (the table read backwards too)
        v, values = v[::-1], values[:, ::-1]
    elif v[0] != 0.0:
        raise IESError(f"type C vertical angles start at {v[0]:g} degrees (0 or 90 are read)")
    return v, h, values


def _type_b(v, h, values):
    # Type B: the file's vertical angles are the node's horizontal ones and back.
    values = values.T.copy()
    h, v = v, h
    if h[-1] != 90.0:
        raise IESError("type B angles must end at 90 degrees")
    if h[0] == 0.0:
        h = np.concatenate([90.0 - h[:0:-1], 90.0 + h])
        values = np.concatenate([values[:0:-1], values], axis=0)
    elif h[0] == -90.0:
        h = h + 90.0
    h = np.append(h, 360.0)
    values = np.concatenate([values, values[:1]], axis=0)
    if v[-1] != 90.0:
        raise IESError("type B angles must end at 90 degrees")
    if v[0] == 0.0:
        v = np.concatenate([90.0 - v[:0:-1], 90.0 + v])
        values = np.concatenate([values[:, :0:-1], values], axis=1)
    elif v[0] == -90.0:
        v = v + 90.0
    return v, h, values


def _cubic(a, b, c, d, x):
    """Catmull-Rom through b (x = 0) and c (x = 1): Cycles' cubic_interp."""
    return 0.5 * (((d + 3.0 * (b - c) - a) * x + (2.0 * a - 5.0 * b + 4.0 * c - d)) * x
                  + (c - a)) * x + b


def evaluate(profile, local):
    """(k,) the profile's value for unit directions ``local`` (k, 3) in the light's frame
    (from the light towards what it lights)."""
    v, h, values = profile.arrays()
    local = np.asarray(local, np.float64).reshape(-1, 3)
    norm = np.linalg.norm(local, axis=1)
    w = local / np.where(norm > 0, norm, 1.0)[:, None]
    v_angle = np.arccos(np.clip(-w[:, 2], -1.0, 1.0))
    h_angle = np.arctan2(w[:, 0], w[:, 1]) + math.pi
    return interpolate(v, h, values, v_angle, h_angle)


def interpolate(v, h, values, v_angle, h_angle):
    """Cycles' kernel_ies_interp over arrays of angles."""
    v_num, h_num = len(v), len(h)
    out = np.zeros(np.shape(v_angle))
    if v_num < 2 or h_num < 2:
        return out
    inside = (v_angle >= v[0]) & (v_angle < v[-1]) & (h_angle >= h[0]) & (h_angle < h[-1])
    if not inside.any():
        return out
    va, ha = v_angle[inside], h_angle[inside]
    wrap_h = h[0] < _EPS and h[-1] > 2 * math.pi - _EPS
    wrap_vlow, wrap_vhigh = v[0] < _EPS, v[-1] > math.pi - _EPS
    # the first index whose next angle is at or above the angle (Cycles' linear search)
    vi = np.clip(np.searchsorted(v, va, side="left") - 1, 0, v_num - 2)
    hi = np.clip(np.searchsorted(h, ha, side="left") - 1, 0, h_num - 2)
    v_frac = (va - v[vi]) / (v[vi + 1] - v[vi])
    h_frac = (ha - h[hi]) / (h[hi + 1] - h[hi])

    def vertical(col, valid):
        col = np.clip(col, 0, h_num - 1)
        row = values[col]
        take = lambda j: np.take_along_axis(row, np.clip(j, 0, v_num - 1)[:, None], 1)[:, 0]
        a = np.where(vi > 0, take(vi - 1), take(np.ones_like(vi)) if wrap_vlow else 0.0)
        b, c = take(vi), take(vi + 1)
        d = np.where(vi + 2 < v_num, take(vi + 2),
                     take(np.full_like(vi, v_num - 2)) if wrap_vhigh else 0.0)
        return np.where(valid, _cubic(a, b, c, d, v_frac), 0.0)

    ones = np.ones(hi.shape, bool)
    a = np.where(hi > 0, vertical(hi - 1, ones),
                 vertical(np.full_like(hi, h_num - 2), ones) if wrap_h else 0.0)
    b, c = vertical(hi, ones), vertical(hi + 1, ones)
    d = np.where(hi + 2 < h_num, vertical(hi + 2, ones),
                 vertical(np.ones_like(hi), ones) if wrap_h else 0.0)
    out[inside] = np.maximum(_cubic(a, b, c, d, h_frac), 0.0)
    return out


# ------------------------------------------------------------------ photon directions

_V_CELLS, _H_CELLS, _SUB = 256, 128, 4


@dataclass
class DirectionTable:
    """A piecewise-constant density over (cos v, h) cells in proportion to the profile
    (times ``extra``, e.g. a spot's cone): ``mean`` the profile's mean over the sphere
    (times extra), and ``sample`` directions with their density."""
    cos_edges: np.ndarray
    h_edges: np.ndarray
    cdf: np.ndarray
    pdf_cell: np.ndarray  # per cell, density in solid angle
    mean: float


def direction_table(profile, extra=None):
    """The table of ``profile`` (a Profile) times ``extra`` (a function of local unit
    directions (k, 3) -> (k,), or None). Each cell's weight is the largest of its
    sub-samples (and a floor of 1e-3 of the mean on every cell with any light), so no
    direction that emits has zero density: the photons stay unbiased."""
    # cells uniform in the vertical angle (profiles are tabulated by angle), each of the
    # solid angle its cos band and h width give
    v_edges = np.linspace(0.0, math.pi, _V_CELLS + 1)
    cos_edges = np.cos(v_edges)  # decreasing: v = 0 is cos 1 (w_z = -1 in the frame)
    h_edges = np.linspace(0.0, 2 * math.pi, _H_CELLS + 1)
    fv = (np.arange(_SUB) + 0.5) / _SUB
    vs = (v_edges[:-1, None] + np.diff(v_edges)[:, None] * fv[None, :]).reshape(-1)
    hs = (h_edges[:-1, None] + np.diff(h_edges)[:, None] * fv[None, :]).reshape(-1)
    vv, hh = np.meshgrid(vs, hs, indexing="ij")
    local = _local_from_angles(vv.ravel(), hh.ravel())
    f = evaluate(profile, local)
    if extra is not None:
        f = f * extra(local)
    f = f.reshape(_V_CELLS, _SUB, _H_CELLS, _SUB)
    solid = (cos_edges[:-1] - cos_edges[1:])[:, None] * np.diff(h_edges)[None, :]
    # the mean over the sphere: sub-samples are uniform in angle, so weight by sin v
    sin_w = np.sin(vv).reshape(_V_CELLS, _SUB, _H_CELLS, _SUB)
    cell_mean = (f * sin_w).sum(axis=(1, 3)) / np.maximum(sin_w.sum(axis=(1, 3)), 1e-300)
    mean = float((cell_mean * solid).sum() / (4 * math.pi))
    weight = f.max(axis=(1, 3))
    if mean > 0:
        weight = np.where(weight > 0, np.maximum(weight, 1e-3 * mean), 0.0)
    mass = (weight * solid).ravel()
    total = mass.sum()
    cdf = np.cumsum(mass) / total if total > 0 else np.zeros_like(mass)
    pdf_cell = np.where(solid > 0, weight / max(total, 1e-300), 0.0)
    return DirectionTable(cos_edges, h_edges, cdf, pdf_cell, mean)


def _local_from_angles(v_angle, h_angle):
    """Unit local directions for the node's angles (the inverse of ``evaluate``'s)."""
    s = np.sin(v_angle)
    phi = h_angle - math.pi  # atan2(x, y) = phi
    return np.stack([s * np.sin(phi), s * np.cos(phi), -np.cos(v_angle)], axis=1)


def sample(table, n, rng):
    """n local unit directions drawn from ``table`` and their densities (per sr)."""
    u = rng.random(n)
    cell = np.minimum(np.searchsorted(table.cdf, u * table.cdf[-1], side="right"),
                      table.cdf.size - 1)
    iv, ih = np.divmod(cell, _H_CELLS)
    c0, c1 = table.cos_edges[iv], table.cos_edges[iv + 1]
    cos_v = c0 + (c1 - c0) * rng.random(n)
    h_angle = table.h_edges[ih] + (table.h_edges[ih + 1] - table.h_edges[ih]) * rng.random(n)
    v_angle = np.arccos(np.clip(cos_v, -1.0, 1.0))
    return _local_from_angles(v_angle, h_angle), table.pdf_cell[iv, ih]
