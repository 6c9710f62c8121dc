"""A seeded simulated world: textured planes (a room, boxes) and landmark points.

Geometry: every surface is a :class:`TexturedPlane`, a rectangle ``origin + a axis_u + b axis_v`` with
``0 <= a <= size[0]``, ``0 <= b <= size[1]``, seen from the side of its normal ``axis_u x axis_v``
(``two_sided`` planes from both). W is gravity-aligned with z up (DESIGN.md, Conventions); the room
floor is z = 0.

Textures are procedural and deterministic per seed (no image files, no licence question): dead-leaves
shapes (discs, ellipses, rotated rectangles and triangles of random grey: T/X junctions and corners for
feature detectors), multi-octave value noise (gradients at many scales) and checker patches. Texel
(row i, column j) of a plane's texture has its centre at ``a = (j + 0.5) s_u, b = (i + 0.5) s_v``
with ``s_u = size[0] / W`` and ``s_v = size[1] / H``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]
TextureArray = NDArray[np.float32]

_AXIS_TOL = 1e-9
_MAX_TEXELS = 64_000_000  # per plane: a larger texture is almost certainly a unit mistake


class WorldError(ValueError):
    """Invalid world geometry, texture or generator parameter (the message names the field)."""


def _vec3(x: ArrayLike, name: str) -> FloatArray:
    a = np.asarray(x, dtype=np.float64)
    if a.shape != (3,) or not np.all(np.isfinite(a)):
        raise WorldError(f"{name} must be a finite 3-vector, got {a.tolist()}")
    return a


def _colour(x: ArrayLike, name: str) -> FloatArray:
    c = np.asarray(x, dtype=np.float64)
    if c.shape != (3,) or not np.all((c >= 0.0) & (c <= 1.0)):
        raise WorldError(f"{name} must be a BGR triple in [0, 1], got {c.tolist()}")
    return c


@dataclass(frozen=True, eq=False)
class TexturedPlane:
    """A textured rectangle (see module docstring). Colour is ``lo + (hi - lo) * texture`` (BGR)."""

    origin: FloatArray
    axis_u: FloatArray
    axis_v: FloatArray
    size: tuple[float, float]
    texture: NDArray[np.floating[Any]]  # stored as read-only float32
    colour_lo: FloatArray = field(default_factory=lambda: np.zeros(3))
    colour_hi: FloatArray = field(default_factory=lambda: np.ones(3))
    two_sided: bool = False
    name: str = ""

    def __post_init__(self) -> None:
        label = f"TexturedPlane {self.name!r}"
        o = _vec3(self.origin, f"{label}.origin")
        u = _vec3(self.axis_u, f"{label}.axis_u")
        v = _vec3(self.axis_v, f"{label}.axis_v")
        if abs(np.linalg.norm(u) - 1.0) > _AXIS_TOL or abs(np.linalg.norm(v) - 1.0) > _AXIS_TOL:
            raise WorldError(f"{label}: axis_u and axis_v must be unit vectors, got {u}, {v}")
        if abs(float(u @ v)) > _AXIS_TOL:
            raise WorldError(f"{label}: axis_u and axis_v must be orthogonal, dot = {float(u @ v):.3g}")
        su, sv = (float(s) for s in self.size)
        if not (math.isfinite(su) and math.isfinite(sv) and su > 0.0 and sv > 0.0):
            raise WorldError(f"{label}.size must be two positive lengths [m], got {self.size}")
        tex = np.asarray(self.texture)
        if tex.ndim != 2 or tex.shape[0] < 1 or tex.shape[1] < 1 or tex.size > _MAX_TEXELS:
            raise WorldError(
                f"{label}.texture must be a 2-D array of 1..{_MAX_TEXELS} texels, got {tex.shape}"
            )
        tex = np.ascontiguousarray(tex, dtype=np.float32)
        if not np.all(np.isfinite(tex)) or tex.min() < 0.0 or tex.max() > 1.0:
            raise WorldError(f"{label}.texture values must be finite and in [0, 1]")
        tex.setflags(write=False)
        lo = _colour(self.colour_lo, f"{label}.colour_lo")
        hi = _colour(self.colour_hi, f"{label}.colour_hi")
        for name, value in (
            ("origin", o),
            ("axis_u", u),
            ("axis_v", v),
            ("colour_lo", lo),
            ("colour_hi", hi),
        ):
            value.setflags(write=False)
            object.__setattr__(self, name, value)
        object.__setattr__(self, "size", (su, sv))
        object.__setattr__(self, "texture", tex)

    @property
    def normal(self) -> FloatArray:
        """Unit normal ``axis_u x axis_v``: the side the plane is seen from."""
        return np.cross(self.axis_u, self.axis_v)

    @property
    def texel_size(self) -> tuple[float, float]:
        """(s_u, s_v): metres per texel along axis_u and axis_v."""
        return self.size[0] / self.texture.shape[1], self.size[1] / self.texture.shape[0]

    def point(self, a: ArrayLike, b: ArrayLike) -> FloatArray:
        """World points (..., 3) at plane coordinates (a, b) [m]."""
        aa = np.asarray(a, dtype=np.float64)[..., None]
        bb = np.asarray(b, dtype=np.float64)[..., None]
        return self.origin + aa * self.axis_u + bb * self.axis_v

    def corners(self) -> FloatArray:
        """The four corners (4, 3) at (0, 0), (su, 0), (su, sv), (0, sv)."""
        su, sv = self.size
        return self.point(np.array([0.0, su, su, 0.0]), np.array([0.0, 0.0, sv, sv]))

    @property
    def area(self) -> float:
        return self.size[0] * self.size[1]


@dataclass(frozen=True)
class Box:
    """An upright box on the floor: footprint centre (x, y), size (sx, sy, sz) [m], yaw [rad] about z."""

    centre_xy: tuple[float, float]
    size: tuple[float, float, float]
    yaw: float = 0.0

    def footprint(self) -> FloatArray:
        """The four footprint corners (4, 2) in W, counter-clockwise."""
        hx, hy = 0.5 * self.size[0], 0.5 * self.size[1]
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        local = np.array([[-hx, -hy], [hx, -hy], [hx, hy], [-hx, hy]])
        return local @ np.array([[c, s], [-s, c]]) + np.asarray(self.centre_xy)

    def distance_xy(self, points_xy: ArrayLike) -> NDArray[np.float64]:
        """Horizontal distance (N,) of points (N, 2) to the footprint (0 inside)."""
        p = np.asarray(points_xy, dtype=np.float64).reshape(-1, 2) - np.asarray(self.centre_xy)
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        local = p @ np.array([[c, -s], [s, c]])
        d = np.abs(local) - 0.5 * np.asarray(self.size[:2])
        return np.asarray(np.hypot(np.maximum(d[:, 0], 0.0), np.maximum(d[:, 1], 0.0)))


@dataclass(frozen=True)
class World:
    """Planes (the rendered geometry), landmark points (N, 3) with ids, and the room/boxes they came from."""

    planes: tuple[TexturedPlane, ...]
    landmarks: FloatArray
    landmark_ids: NDArray[np.int64]
    room_lo: FloatArray | None = None
    room_hi: FloatArray | None = None
    boxes: tuple[Box, ...] = ()
    seed: int | None = None

    def __post_init__(self) -> None:
        if len(self.planes) == 0:
            raise WorldError("World.planes must not be empty")
        lm = np.asarray(self.landmarks, dtype=np.float64).reshape(-1, 3)
        ids = np.asarray(self.landmark_ids, dtype=np.int64).reshape(-1)
        if lm.shape[0] != ids.shape[0]:
            raise WorldError(f"World: {lm.shape[0]} landmarks but {ids.shape[0]} landmark_ids")
        if not np.all(np.isfinite(lm)):
            raise WorldError("World.landmarks must be finite")
        if np.unique(ids).size != ids.size:
            raise WorldError("World.landmark_ids must be unique")
        object.__setattr__(self, "planes", tuple(self.planes))
        object.__setattr__(self, "landmarks", lm)
        object.__setattr__(self, "landmark_ids", ids)

    @property
    def n_texels(self) -> int:
        return sum(int(p.texture.size) for p in self.planes)


# --- procedural textures -------------------------------------------------------------------------------


def _shape_hw(shape: tuple[int, int]) -> tuple[int, int]:
    h, w = int(shape[0]), int(shape[1])
    if h < 1 or w < 1 or h * w > _MAX_TEXELS:
        raise WorldError(f"texture shape must be positive and at most {_MAX_TEXELS} texels, got {shape}")
    return h, w


def value_noise(
    shape: tuple[int, int],
    rng: np.random.Generator,
    octaves: int = 5,
    base_cells: float = 4.0,
    persistence: float = 0.55,
) -> TextureArray:
    """Multi-octave value noise in [0, 1]: random lattices of 2^k base_cells cells, bicubically
    upsampled and summed with weights persistence^k (fractal gradients at every scale)."""
    h, w = _shape_hw(shape)
    if octaves < 1 or base_cells <= 0 or not 0.0 < persistence <= 1.0:
        raise WorldError(
            f"value_noise: octaves >= 1, base_cells > 0, persistence in (0, 1], got "
            f"{octaves}, {base_cells}, {persistence}"
        )
    out = np.zeros((h, w), dtype=np.float32)
    total = 0.0
    long_side = max(h, w)
    for k in range(octaves):
        cells = base_cells * 2.0**k
        step = long_side / cells  # texels per lattice cell (the same in both directions)
        if step < 1.0:
            break
        gh, gw = math.ceil(h / step) + 3, math.ceil(w / step) + 3
        lattice = rng.random((gh, gw), dtype=np.float32)
        up = cv2.resize(lattice, (round(gw * step), round(gh * step)), interpolation=cv2.INTER_CUBIC)
        oy, ox = int(rng.integers(0, max(1, up.shape[0] - h))), int(rng.integers(0, max(1, up.shape[1] - w)))
        weight = persistence**k
        out += weight * up[oy : oy + h, ox : ox + w]
        total += weight
    out /= np.float32(total)
    lo, hi = float(out.min()), float(out.max())
    return np.asarray((out - lo) / max(hi - lo, 1e-6), dtype=np.float32)


def checker(shape: tuple[int, int], square: int, phase: tuple[int, int] = (0, 0)) -> TextureArray:
    """A checkerboard of ``square`` x ``square`` texel cells: 1 where (row // s + col // s) is even."""
    h, w = _shape_hw(shape)
    if square < 1:
        raise WorldError(f"checker: square must be >= 1 texel, got {square}")
    r = (np.arange(h) + phase[0]) // square
    c = (np.arange(w) + phase[1]) // square
    return np.asarray(((r[:, None] + c[None, :]) % 2 == 0), dtype=np.float32)


def blobs(
    shape: tuple[int, int],
    rng: np.random.Generator,
    n: int,
    radius: tuple[float, float],
    background: float = 0.5,
) -> TextureArray:
    """Dead-leaves image in [0, 1]: ``n`` antialiased discs, ellipses, rotated rectangles and triangles
    of random grey, radii drawn with density ~ r^-3 in ``radius`` [texels] (scale-invariant
    statistics, occlusions make T-junctions)."""
    h, w = _shape_hw(shape)
    r0, r1 = float(radius[0]), float(radius[1])
    if n < 0 or not 0.5 <= r0 <= r1:
        raise WorldError(f"blobs: n >= 0 and 0.5 <= radius[0] <= radius[1], got {n}, {radius}")
    # Draw on an 8-bit canvas (OpenCV antialiases only 8-bit images).
    img = np.full((h, w), round(255 * background), dtype=np.uint8)
    u = rng.random(n)
    radii = 1.0 / np.sqrt(u / r0**2 + (1.0 - u) / r1**2) if r1 > r0 else np.full(n, r0)  # p(r) ~ r^-3
    kinds = rng.integers(0, 4, n)
    greys = rng.integers(0, 256, n)
    centres = rng.random((n, 2)) * np.array([w, h])
    angles = rng.random(n) * 360.0
    aspect = 0.35 + 0.65 * rng.random(n)
    tri = rng.random((n, 3)) * 2.0 * math.pi
    shift = 16  # cv2 drawing with 4 fractional bits
    # All shape parameters are computed vectorised; the loop only calls OpenCV.
    cxy = np.round(centres * shift).astype(np.int64).tolist()
    r_i = np.maximum(1, np.round(radii * shift)).astype(np.int64).tolist()
    r_minor = np.maximum(1, np.round(radii * aspect * shift)).astype(np.int64).tolist()
    th = np.radians(angles)
    ca, sa = np.cos(th), np.sin(th)
    hx, hy = radii, radii * aspect
    rect = np.stack(
        [
            centres + np.stack([sx * hx * ca - sy * hy * sa, sx * hx * sa + sy * hy * ca], axis=-1)
            for sx, sy in ((-1, -1), (1, -1), (1, 1), (-1, 1))
        ],
        axis=1,
    )  # (n, 4, 2)
    trig = centres[:, None, :] + radii[:, None, None] * np.stack([np.cos(tri), np.sin(tri)], axis=-1)
    rect_i = np.round(rect * shift).astype(np.int32)
    trig_i = np.round(trig * shift).astype(np.int32)
    kinds_l, greys_l, angles_l = kinds.tolist(), greys.tolist(), angles.tolist()
    aa = cv2.LINE_AA
    for i in range(n):
        g, kind = greys_l[i], kinds_l[i]
        if kind == 0:
            cv2.circle(img, cxy[i], r_i[i], g, -1, aa, 4)
        elif kind == 1:
            cv2.ellipse(img, cxy[i], (r_i[i], r_minor[i]), angles_l[i], 0.0, 360.0, g, -1, aa, 4)
        elif kind == 2:
            cv2.fillPoly(img, [rect_i[i]], g, aa, 4)
        else:
            cv2.fillPoly(img, [trig_i[i]], g, aa, 4)
    return np.asarray(img, dtype=np.float32) / np.float32(255.0)


def surface_texture(shape: tuple[int, int], rng: np.random.Generator, texel_size: float) -> TextureArray:
    """The texture of a room surface or box face: dead leaves (3 cm to 0.6 m) modulated by value noise,
    plus a few high-contrast checker patches ("calibration posters"), in [0.04, 0.96]."""
    h, w = _shape_hw(shape)
    if not texel_size > 0.0:
        raise WorldError(f"surface_texture: texel_size must be > 0 m, got {texel_size}")
    area_m2 = h * w * texel_size**2
    r_lo = max(1.0, 0.03 / texel_size)
    r_hi = max(r_lo, min(0.6 / texel_size, 0.5 * max(h, w)))
    n_shapes = int(min(20000, max(20, 12.0 * area_m2 / (math.pi * 0.08**2))))
    leaves = blobs((h, w), rng, n_shapes, (r_lo, r_hi))
    noise = value_noise((h, w), rng, octaves=6, base_cells=max(1.0, max(h, w) * texel_size / 1.5))
    tex = leaves * (0.55 + 0.45 * noise)
    n_patches = int(rng.integers(0, 3 + int(area_m2 / 6.0)))
    for _ in range(n_patches):
        sq = max(2, round(float(rng.uniform(0.04, 0.12)) / texel_size))
        ph, pw = int(rng.integers(3, 7)) * sq, int(rng.integers(3, 7)) * sq
        if ph >= h or pw >= w:
            continue
        y0, x0 = int(rng.integers(0, h - ph)), int(rng.integers(0, w - pw))
        tex[y0 : y0 + ph, x0 : x0 + pw] = 0.1 + 0.8 * checker((ph, pw), sq)
    return np.asarray(0.04 + 0.92 * np.clip(tex, 0.0, 1.0), dtype=np.float32)


# --- geometry builders ----------------------------------------------------------------------------------


def _texture_shape(size: tuple[float, float], texel_size: float) -> tuple[int, int]:
    return max(2, round(size[1] / texel_size)), max(2, round(size[0] / texel_size))


def _palette(rng: np.random.Generator) -> tuple[FloatArray, FloatArray]:
    """A random dark and light BGR colour pair (the light one bright enough for contrast)."""
    hue = rng.random(3)
    lo = 0.02 + 0.2 * hue * rng.random()
    hi = 0.65 + 0.35 * rng.random(3)
    return lo, hi


def _plane(
    origin: ArrayLike,
    axis_u: ArrayLike,
    axis_v: ArrayLike,
    size: tuple[float, float],
    texel_size: float,
    rng: np.random.Generator,
    name: str,
) -> TexturedPlane:
    tex = surface_texture(_texture_shape(size, texel_size), rng, texel_size)
    lo, hi = _palette(rng)
    return TexturedPlane(
        np.asarray(origin, float),
        np.asarray(axis_u, float),
        np.asarray(axis_v, float),
        size,
        tex,
        lo,
        hi,
        name=name,
    )


def room_planes(
    lo: ArrayLike, hi: ArrayLike, texel_size: float, rng: np.random.Generator
) -> list[TexturedPlane]:
    """The six inward-facing faces of the axis-aligned room [lo, hi]: floor, ceiling, four walls."""
    l, h = _vec3(lo, "room lo"), _vec3(hi, "room hi")
    if np.any(h - l <= 0.0):
        raise WorldError(f"room: hi must exceed lo on every axis, got lo={l.tolist()}, hi={h.tolist()}")
    L = h - l
    ex, ey, ez = np.eye(3)
    # (origin, axis_u, axis_v, size, name); the normal axis_u x axis_v points into the room.
    faces: list[tuple[ArrayLike, FloatArray, FloatArray, tuple[float, float], str]] = [
        (l, ex, ey, (L[0], L[1]), "floor"),
        ([l[0], h[1], h[2]], ex, -ey, (L[0], L[1]), "ceiling"),
        ([l[0], l[1], h[2]], ex, -ez, (L[0], L[2]), "wall -y"),
        ([h[0], h[1], h[2]], -ex, -ez, (L[0], L[2]), "wall +y"),
        ([l[0], h[1], h[2]], -ey, -ez, (L[1], L[2]), "wall -x"),
        ([h[0], l[1], h[2]], ey, -ez, (L[1], L[2]), "wall +x"),
    ]
    return [_plane(o, u, v, s, texel_size, rng, n) for o, u, v, s, n in faces]


def box_planes(
    box: Box, texel_size: float, rng: np.random.Generator, floor_z: float = 0.0
) -> list[TexturedPlane]:
    """The five visible outward-facing faces of an upright box standing on the floor (no bottom)."""
    sx, sy, sz = box.size
    c, s = math.cos(box.yaw), math.sin(box.yaw)
    ax, ay, ez = np.array([c, s, 0.0]), np.array([-s, c, 0.0]), np.array([0.0, 0.0, 1.0])
    mid = np.array([box.centre_xy[0], box.centre_xy[1], floor_z + 0.5 * sz])
    top = mid + 0.5 * sz * ez
    planes = [_plane(top - 0.5 * sx * ax - 0.5 * sy * ay, ax, ay, (sx, sy), texel_size, rng, "box top")]
    # A side with outward normal n: axis_v = -z (texture rows run down, as on the walls), so
    # axis_u = n x z makes axis_u x axis_v = n.
    for n, half, width in ((-ay, 0.5 * sy, sx), (ay, 0.5 * sy, sx), (-ax, 0.5 * sx, sy), (ax, 0.5 * sx, sy)):
        u = np.cross(n, ez)
        origin = mid + half * n - 0.5 * width * u + 0.5 * sz * ez
        planes.append(_plane(origin, u, -ez, (width, sz), texel_size, rng, "box side"))
    return planes


def sample_surface_points(
    planes: Sequence[TexturedPlane], n: int, rng: np.random.Generator, margin: float = 0.02
) -> FloatArray:
    """``n`` points (n, 3) uniform by area on the planes, at least ``margin`` [m] inside each edge."""
    if n < 0:
        raise WorldError(f"number of landmarks must be >= 0, got {n}")
    if n == 0:
        return np.zeros((0, 3))
    areas = np.array([max(p.size[0] - 2 * margin, 0.0) * max(p.size[1] - 2 * margin, 0.0) for p in planes])
    if areas.sum() <= 0.0:
        raise WorldError(f"no plane is larger than twice the landmark margin {margin} m")
    which = rng.choice(len(planes), size=n, p=areas / areas.sum())
    ab = rng.random((n, 2))
    out = np.empty((n, 3))
    for k, p in enumerate(planes):
        sel = which == k
        if np.any(sel):
            a = margin + ab[sel, 0] * (p.size[0] - 2 * margin)
            b = margin + ab[sel, 1] * (p.size[1] - 2 * margin)
            out[sel] = p.point(a, b)
    return out


def make_room_world(
    seed: int = 0,
    room_size: tuple[float, float, float] = (10.0, 8.0, 3.5),
    n_boxes: int = 6,
    texel_size: float = 0.01,
    n_landmarks: int = 2000,
    keep_out_xy: ArrayLike | None = None,
    clearance: float = 0.8,
    box_size: tuple[float, float] = (0.4, 1.4),
    box_height: tuple[float, float] = (0.3, 2.0),
) -> World:
    """A room ``room_size`` [m] centred on the origin with its floor at z = 0, ``n_boxes`` textured boxes
    placed by seeded rejection sampling at least ``clearance`` [m] from every ``keep_out_xy`` point
    (the path, (K, 2)), from the walls and from each other, and ``n_landmarks`` points on the surfaces.
    Everything is a deterministic function of the arguments."""
    Lx, Ly, Lz = (float(x) for x in room_size)
    if not (Lx > 0 and Ly > 0 and Lz > 0):
        raise WorldError(f"room_size must be three positive lengths [m], got {room_size}")
    if not 0.0005 <= texel_size <= 0.5:
        raise WorldError(f"texel_size must be in [0.0005, 0.5] m, got {texel_size}")
    if n_boxes < 0:
        raise WorldError(f"n_boxes must be >= 0, got {n_boxes}")
    if not 0.0 < box_size[0] <= box_size[1] or not 0.0 < box_height[0] <= box_height[1]:
        raise WorldError(
            f"box_size and box_height must be ranges of positive lengths, got {box_size}, {box_height}"
        )
    lo, hi = np.array([-Lx / 2, -Ly / 2, 0.0]), np.array([Lx / 2, Ly / 2, Lz])
    keep = (
        np.zeros((0, 2)) if keep_out_xy is None else np.asarray(keep_out_xy, dtype=np.float64).reshape(-1, 2)
    )
    # Independent streams: the layout does not change when the texture generator changes, and vice versa.
    layout_rng = np.random.default_rng([seed, 1])
    boxes: list[Box] = []
    attempts = 0
    while len(boxes) < n_boxes:
        attempts += 1
        if attempts > 2000 * max(1, n_boxes):
            raise WorldError(
                f"could not place {n_boxes} boxes in a {Lx}x{Ly} m room with clearance {clearance} m "
                f"from the path and each other (placed {len(boxes)}); use fewer or smaller boxes"
            )
        sx, sy = layout_rng.uniform(*box_size, 2)
        sz = float(layout_rng.uniform(*box_height))
        half_diag = 0.5 * math.hypot(sx, sy)
        cx = (
            float(layout_rng.uniform(lo[0] + half_diag + 0.05, hi[0] - half_diag - 0.05))
            if Lx > 2 * half_diag + 0.1
            else 0.0
        )
        cy = (
            float(layout_rng.uniform(lo[1] + half_diag + 0.05, hi[1] - half_diag - 0.05))
            if Ly > 2 * half_diag + 0.1
            else 0.0
        )
        box = Box((cx, cy), (float(sx), float(sy), min(sz, Lz)), float(layout_rng.uniform(-math.pi, math.pi)))
        if keep.shape[0] and box.distance_xy(keep).min() < clearance:
            continue
        if any(
            math.hypot(cx - b.centre_xy[0], cy - b.centre_xy[1])
            < half_diag + 0.5 * math.hypot(b.size[0], b.size[1]) + 0.3
            for b in boxes
        ):
            continue
        boxes.append(box)
    tex_rng = np.random.default_rng([seed, 2])
    planes = room_planes(lo, hi, texel_size, tex_rng)
    for b in boxes:
        planes.extend(box_planes(b, texel_size, tex_rng))
    lm_rng = np.random.default_rng([seed, 3])
    landmarks = sample_surface_points(planes, n_landmarks, lm_rng)
    return World(
        tuple(planes), landmarks, np.arange(landmarks.shape[0], dtype=np.int64), lo, hi, tuple(boxes), seed
    )
