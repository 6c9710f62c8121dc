"""Ray-casting renderer of a :class:`~slam_service.sim.world.World` through our camera models
(notes 2.2 un-projection, with distortion): mono, stereo and RGB-D images.

Per camera, once (:class:`CameraRenderer`): every pixel (or every sub-pixel sample when supersampling)
is un-projected with ``CameraModel.unproject`` to a unit ray in the camera frame; the rays are fixed in
that frame, so a frame costs only their rotation into W, the ray-plane intersections and the texture
look-ups. Textures are sampled trilinearly from a MIP pyramid (level chosen from the pixel footprint on
the plane) so distant and grazing surfaces do not alias; ``supersample = n`` averages n x n rays per
pixel on top of that (antialiased edges). Pixels whose ray is invalid (outside the distortion's valid
region) or hits nothing are ``background`` and have depth 0 (invalid).

Depth is the z-depth along the optical axis (z of the hit point in the camera frame), in metres;
:func:`depth_to_png16` turns it into the 16-bit PNG convention of TUM RGB-D (value = depth x
depth_scale, 0 = invalid).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

from slam_service.geometry.camera import CameraModel
from slam_service.sim.world import TexturedPlane, World

FloatArray = NDArray[np.float64]
F32 = NDArray[np.float32]
IntArray = NDArray[np.int64]

# OpenCV's BGR -> grey weights (cv2.cvtColor COLOR_BGR2GRAY), so grey = cvtColor(bgr) up to rounding.
_LUMA_BGR = np.array([0.114, 0.587, 0.299])
_MAX_LEVELS = 14
_ATLAS_MAX = 32000  # cv2.remap needs source and destination sides < SHRT_MAX
_REMAP_COLS = 1024  # the hit list is sampled as a (rows, _REMAP_COLS) image
_CONE_FRACTION = 0.5  # test rays against a plane's bounding cone when it covers less than this share


class RenderError(ValueError):
    """Bad renderer input: options, poses, array shapes (the message names the field)."""


@dataclass(frozen=True)
class RenderOptions:
    """Image formation. DN = 255 gain colour vignette + N(0, noise_sigma^2), rounded and clipped to 8 bit.

    supersample: n x n rays per pixel (1 = one ray through the pixel centre).
    mipmap: trilinear MIP filtering (False: bilinear on the full-resolution texture, aliases).
    noise_sigma: Gaussian image noise [DN]; needs an ``rng`` in ``render``.
    vignetting: v in 1 - v r^2, r = 1 at the image corner farthest from (cu, cv).
    gain: brightness factor.
    background: grey level in [0, 1] of rays that hit nothing.
    """

    supersample: int = 1
    mipmap: bool = True
    noise_sigma: float = 0.0
    vignetting: float = 0.0
    gain: float = 1.0
    background: float = 0.0

    def __post_init__(self) -> None:
        if (
            isinstance(self.supersample, bool)
            or not isinstance(self.supersample, int)
            or not 1 <= self.supersample <= 8
        ):
            raise RenderError(f"RenderOptions.supersample must be an int in [1, 8], got {self.supersample!r}")
        if not (math.isfinite(self.noise_sigma) and self.noise_sigma >= 0.0):
            raise RenderError(f"RenderOptions.noise_sigma must be >= 0 DN, got {self.noise_sigma}")
        if not (math.isfinite(self.vignetting) and 0.0 <= self.vignetting < 1.0):
            raise RenderError(f"RenderOptions.vignetting must be in [0, 1), got {self.vignetting}")
        if not (math.isfinite(self.gain) and self.gain > 0.0):
            raise RenderError(f"RenderOptions.gain must be > 0, got {self.gain}")
        if not 0.0 <= self.background <= 1.0:
            raise RenderError(f"RenderOptions.background must be in [0, 1], got {self.background}")


def _pyramid(tex: F32) -> list[F32]:
    """MIP levels by 2x2 box averaging; odd sizes are padded by edge replication first, so texel j of
    level k covers texels 2j, 2j+1 of level k-1 and the texel size doubles exactly."""
    levels = [np.ascontiguousarray(tex, dtype=np.float32)]
    while len(levels) < _MAX_LEVELS and max(levels[-1].shape) > 1:
        t = levels[-1]
        h, w = t.shape
        if h % 2 or w % 2:
            t = np.pad(t, ((0, h % 2), (0, w % 2)), mode="edge")
        t = 0.25 * (t[0::2, 0::2] + t[1::2, 0::2] + t[0::2, 1::2] + t[1::2, 1::2])
        levels.append(np.ascontiguousarray(t, dtype=np.float32))
    return levels


def _shelf_pack(items: list[tuple[int, F32]], pos_x: F32, pos_y: F32) -> F32:
    """Pack padded texture rectangles into one float32 image (tallest first, left to right on shelves);
    writes the position of each item's texel (0, 0) (inside its border) to pos_x/pos_y[key]."""
    width = min(_ATLAS_MAX, max(4096, max(t.shape[1] for _, t in items)))
    if max(t.shape[1] for _, t in items) > width:
        raise RenderError(f"a texture is wider than the {_ATLAS_MAX}-texel atlas: use a larger texel_size")
    order = sorted(range(len(items)), key=lambda i: (-items[i][1].shape[0], i))
    placed: list[tuple[int, int, int]] = []
    x = y = shelf = 0
    for i in order:
        h, w = items[i][1].shape
        if x + w > width:
            x, y, shelf = 0, y + shelf, 0
        placed.append((i, x, y))
        x += w
        shelf = max(shelf, h)
    height = y + shelf
    if height > _ATLAS_MAX:
        raise RenderError(
            f"textures need a {width}x{height} atlas, more than {_ATLAS_MAX} rows (cv2.remap's limit): "
            "use a larger texel_size or fewer planes"
        )
    atlas = np.zeros((height, width), dtype=np.float32)
    for i, x0, y0 in placed:
        key, tex = items[i]
        atlas[y0 : y0 + tex.shape[0], x0 : x0 + tex.shape[1]] = tex
        pos_x[key], pos_y[key] = x0 + 1, y0 + 1
    return atlas


class PackedWorld:
    """The planes of a world as arrays, and all MIP levels of all textures in one flat float32 atlas
    (one gather per texel look-up, whatever the plane)."""

    def __init__(self, world: World | Sequence[TexturedPlane], textures: bool = True) -> None:
        """``textures=False`` packs the geometry only (enough for :func:`cast_rays`, not for rendering)."""
        planes = list(world.planes if isinstance(world, World) else world)
        if not planes:
            raise RenderError("PackedWorld: no planes")
        P = len(planes)
        self.n_planes = P
        self.origin = np.stack([p.origin for p in planes])
        self.axis_u = np.stack([p.axis_u for p in planes])
        self.axis_v = np.stack([p.axis_v for p in planes])
        self.normal = np.stack([p.normal for p in planes])
        self.size = np.array([p.size for p in planes], dtype=np.float64)
        self.two_sided = np.array([p.two_sided for p in planes], dtype=bool)
        self.sphere_centre = np.stack([p.point(0.5 * p.size[0], 0.5 * p.size[1]) for p in planes])
        self.sphere_radius = 0.5 * np.hypot(self.size[:, 0], self.size[:, 1])
        self.colour_lo = np.stack([p.colour_lo for p in planes]).astype(np.float32)
        self.colour_hi = np.stack([p.colour_hi for p in planes]).astype(np.float32)
        self.luma_lo = (self.colour_lo.astype(np.float64) @ _LUMA_BGR).astype(np.float32)
        self.luma_hi = (self.colour_hi.astype(np.float64) @ _LUMA_BGR).astype(np.float32)
        self.texel_u = np.array([p.texel_size[0] for p in planes])
        self.texel_v = np.array([p.texel_size[1] for p in planes])
        # Level tables, flattened as plane * _MAX_LEVELS + level. Every level is a rectangle of a 2-D
        # atlas (shelf packing, 1-texel replicated border) so one cv2.remap samples all planes at once.
        self.n_levels = np.zeros(P, dtype=np.int64)
        self.lvl_x = np.zeros(P * _MAX_LEVELS, dtype=np.float32)  # atlas position of texel (0, 0)
        self.lvl_y = np.zeros(P * _MAX_LEVELS, dtype=np.float32)
        self.lvl_wmax = np.zeros(P * _MAX_LEVELS, dtype=np.float32)  # last texel column / row index
        self.lvl_hmax = np.zeros(P * _MAX_LEVELS, dtype=np.float32)
        self.lvl_inv_su = np.ones(P * _MAX_LEVELS, dtype=np.float32)
        self.lvl_inv_sv = np.ones(P * _MAX_LEVELS, dtype=np.float32)
        self.has_textures = textures
        items: list[tuple[int, F32]] = []
        for i, p in enumerate(planes):
            if not textures:
                continue
            levels = _pyramid(p.texture)
            self.n_levels[i] = len(levels)
            for k, lv in enumerate(levels):
                j = i * _MAX_LEVELS + k
                self.lvl_inv_su[j] = 1.0 / (self.texel_u[i] * 2.0**k)
                self.lvl_inv_sv[j] = 1.0 / (self.texel_v[i] * 2.0**k)
                self.lvl_hmax[j], self.lvl_wmax[j] = lv.shape[0] - 1, lv.shape[1] - 1
                items.append((j, np.pad(lv, 1, mode="edge")))
        self.atlas = _shelf_pack(items, self.lvl_x, self.lvl_y) if textures else np.zeros((1, 1), np.float32)
        # log2 of the geometric-mean texel size: the LOD is log2(footprint / texel).
        self.log2_texel = np.log2(np.sqrt(self.texel_u * self.texel_v)).astype(np.float32)


# What the renderer and cast_rays accept: a world, its packed form (reuse it across frames), or planes.
Scene = World | PackedWorld | Sequence[TexturedPlane]


@dataclass
class _Hits:
    t: F32  # distance along the (unit) ray, inf where nothing is hit
    plane: NDArray[np.int32]  # plane index, -1 where nothing is hit
    a: F32  # plane coordinates of the hit [m]
    b: F32
    cos: F32  # |cos| of the incidence angle


def _dot(c: FloatArray, dx: F32, dy: F32, dz: F32) -> F32:
    """c . (dx, dy, dz) for a constant 3-vector c, skipping zero terms (axis-aligned planes cost nothing).
    Plain numpy ufuncs on purpose: a BLAS matmul here spawns threads that fight over the shared cores."""
    out: F32 | None = None
    for ck, dk in ((float(c[0]), dx), (float(c[1]), dy), (float(c[2]), dz)):
        if ck == 0.0:
            continue
        term = dk if ck == 1.0 else (-dk if ck == -1.0 else dk * np.float32(ck))
        out = term.copy() if out is None and term is dk else (term if out is None else out + term)
    return out if out is not None else np.zeros_like(dx)


def _intersect(
    packed: PackedWorld,
    origin: FloatArray,
    dirs: F32,
    view_axis: FloatArray | None = None,
    cos_fov: float = -1.0,
) -> _Hits:
    """Nearest hit of rays ``origin + t d`` with the packed planes; dirs are unit rays stored as
    components (3, N) float32.

    Planes are culled when the ray origin is behind them (one-sided), and by their bounding sphere:
    skipped when the sphere lies outside the view cone (view_axis, cos_fov), and intersected only by the
    rays inside the sphere's cone when that cone is small.
    """
    N = dirs.shape[1]
    t_best = np.full(N, np.inf, dtype=np.float32)
    plane = np.full(N, -1, dtype=np.int32)
    a_best = np.zeros(N, dtype=np.float32)
    b_best = np.zeros(N, dtype=np.float32)
    cos_best = np.ones(N, dtype=np.float32)
    fov = math.acos(max(-1.0, min(1.0, cos_fov)))
    for p in range(packed.n_planes):
        n = packed.normal[p]
        rel = origin - packed.origin[p]
        side = float(n @ rel)  # signed distance of the ray origin to the plane
        if side == 0.0 or (side < 0.0 and not packed.two_sided[p]):
            continue
        vec = packed.sphere_centre[p] - origin
        dist = float(np.linalg.norm(vec))
        r = float(packed.sphere_radius[p])
        idx: IntArray | None = None
        if dist > r:
            half = math.asin(r / dist)
            if view_axis is not None:
                off_axis = math.acos(max(-1.0, min(1.0, float(view_axis @ vec) / dist)))
                if off_axis > fov + half:
                    continue
            share = (1.0 - math.cos(half)) / max(1e-9, 1.0 - math.cos(min(fov, math.pi)))
            if share < _CONE_FRACTION:
                cand = _dot(vec / dist, dirs[0], dirs[1], dirs[2]) >= np.float32(math.cos(half))
                idx = np.flatnonzero(cand)
                if idx.size == 0:
                    continue
        if idx is None:
            dx, dy, dz, tb = dirs[0], dirs[1], dirs[2], t_best
        else:
            dx, dy, dz, tb = dirs[0][idx], dirs[1][idx], dirs[2][idx], t_best[idx]
        denom = _dot(n, dx, dy, dz)
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            t = np.float32(-side) / denom
            ok = t > 0.0
            ok &= t < tb
            su, sv = float(packed.size[p, 0]), float(packed.size[p, 1])
            # |a - su/2| <= su/2 with a = a0 + t (d . u): one test per axis of the rectangle.
            a = _dot(packed.axis_u[p], dx, dy, dz)
            a *= t
            a += np.float32(float(rel @ packed.axis_u[p]))
            ok &= np.abs(a - np.float32(0.5 * su)) <= np.float32(0.5 * su)
            b = _dot(packed.axis_v[p], dx, dy, dz)
            b *= t
            b += np.float32(float(rel @ packed.axis_v[p]))
            ok &= np.abs(b - np.float32(0.5 * sv)) <= np.float32(0.5 * sv)
        sel = np.flatnonzero(ok)
        if sel.size == 0:
            continue
        dst = sel if idx is None else idx[sel]
        t_best[dst] = t[sel]
        plane[dst] = p
        a_best[dst] = a[sel]
        b_best[dst] = b[sel]
        cos_best[dst] = np.abs(denom[sel])
    return _Hits(t_best, plane, a_best, b_best, cos_best)


def cast_rays(world: Scene, origin: ArrayLike, dirs: ArrayLike) -> tuple[FloatArray, NDArray[np.int32]]:
    """Distance (N,) along each ray (N, 3) from ``origin`` (3,) to the nearest plane (inf if none; dirs
    are normalised first) and that plane's index (-1 if none)."""
    packed = world if isinstance(world, PackedWorld) else PackedWorld(world, textures=False)
    o = np.asarray(origin, dtype=np.float64)
    d = np.asarray(dirs, dtype=np.float64)
    if o.shape != (3,) or d.ndim != 2 or d.shape[1] != 3:
        raise RenderError(f"cast_rays: origin must be (3,) and dirs (N, 3), got {o.shape}, {d.shape}")
    norms = np.linalg.norm(d, axis=1)
    if not np.all(np.isfinite(norms) & (norms > 0)):
        raise RenderError("cast_rays: dirs must be finite and non-zero")
    hits = _intersect(packed, o, np.ascontiguousarray((d / norms[:, None]).T, dtype=np.float32))
    return hits.t.astype(np.float64), hits.plane


def _sample_level(packed: PackedWorld, tab: IntArray, a: F32, b: F32) -> F32:
    """Bilinear texture look-up (clamp to edge) at plane coordinates (a, b) [m] in level-table rows
    ``tab``: one cv2.remap over the atlas (exact float bilinear weights in OpenCV 5)."""
    x = np.clip(a * packed.lvl_inv_su[tab] - np.float32(0.5), np.float32(0.0), packed.lvl_wmax[tab])
    y = np.clip(b * packed.lvl_inv_sv[tab] - np.float32(0.5), np.float32(0.0), packed.lvl_hmax[tab])
    x += packed.lvl_x[tab]
    y += packed.lvl_y[tab]
    n = x.size
    rows = max(1, -(-n // _REMAP_COLS))
    mx = np.zeros(rows * _REMAP_COLS, dtype=np.float32)
    my = np.zeros(rows * _REMAP_COLS, dtype=np.float32)
    mx[:n], my[:n] = x, y
    out = cv2.remap(
        packed.atlas, mx.reshape(rows, _REMAP_COLS), my.reshape(rows, _REMAP_COLS), cv2.INTER_LINEAR
    )
    return np.asarray(out.reshape(-1)[:n], dtype=np.float32)


def _shade(packed: PackedWorld, hits: _Hits, idx: IntArray, pix_angle: F32, mipmap: bool) -> F32:
    """Texture value in [0, 1] at the hits ``idx`` (trilinear MIP filtering)."""
    p = hits.plane[idx].astype(np.int64)
    a, b = hits.a[idx], hits.b[idx]
    row0 = p * _MAX_LEVELS
    if not mipmap:
        return _sample_level(packed, row0, a, b)
    # Footprint of the pixel on the plane: t * angle / sqrt(cos) (geometric mean of its two axes).
    cos = np.maximum(hits.cos[idx], np.float32(1e-3))
    lod = np.log2(hits.t[idx] * pix_angle[idx] / np.sqrt(cos)) - packed.log2_texel[p]
    top = (packed.n_levels[p] - 1).astype(np.float32)
    lod = np.clip(lod, np.float32(0.0), top)
    l0 = np.floor(lod)
    frac = lod - l0
    l0i = l0.astype(np.int64)
    l1i = np.minimum(l0i + 1, packed.n_levels[p] - 1)
    v0 = _sample_level(packed, row0 + l0i, a, b)
    blend = np.flatnonzero(frac > 1e-3)
    if blend.size:
        v1 = _sample_level(packed, row0[blend] + l1i[blend], a[blend], b[blend])
        v0[blend] += frac[blend] * (v1 - v0[blend])
    return v0


@dataclass(frozen=True)
class RenderedView:
    """One rendered camera image: ``image`` uint8 (H, W) grey or (H, W, 3) BGR; with depth requested,
    ``depth`` float64 (H, W) z-depth [m] (0 = invalid) and ``plane`` int32 (H, W) (-1 = nothing)
    through the pixel centres."""

    image: NDArray[np.uint8]
    depth: FloatArray | None = None
    plane: NDArray[np.int32] | None = None


def _pose(T: ArrayLike, name: str) -> FloatArray:
    M = np.asarray(T, dtype=np.float64)
    if M.shape != (4, 4) or not np.all(np.isfinite(M)):
        raise RenderError(f"{name} must be a finite 4x4 pose, got shape {M.shape}")
    R = M[:3, :3]
    if (
        not np.allclose(R.T @ R, np.eye(3), atol=1e-6)
        or np.linalg.det(R) < 0
        or not np.allclose(M[3], [0, 0, 0, 1])
    ):
        raise RenderError(f"{name} must be a rigid transform (rotation block orthonormal, last row 0 0 0 1)")
    return M


class CameraRenderer:
    """Renders a world through one camera; the (sub-)pixel rays are computed once here."""

    def __init__(self, camera: CameraModel, options: RenderOptions | None = None) -> None:
        self.camera = camera
        self.options = options or RenderOptions()
        W, H, n = camera.width, camera.height, self.options.supersample
        self.shape = (H, W)
        # Pixel-centre rays: depth, plane ids, footprint angle and (n = 1) the image.
        vv, uu = np.mgrid[0:H, 0:W].astype(np.float64)
        centres = np.stack([uu, vv], axis=-1).reshape(-1, 2)
        rays, valid = camera.unproject(centres)
        rays = np.where(valid[:, None], rays, 0.0)
        self.center_rays_f64 = np.ascontiguousarray(rays.T)  # (3, H W)
        self.center_rays = self.center_rays_f64.astype(np.float32)
        self.center_valid = np.asarray(valid, dtype=bool)
        # Angular size of a pixel from the ray differences to the neighbours (central differences).
        grid = rays.reshape(H, W, 3)
        du = np.gradient(grid, axis=1) if W > 1 else np.zeros_like(grid)
        dv = np.gradient(grid, axis=0) if H > 1 else np.zeros_like(grid)
        ang = np.sqrt(np.linalg.norm(du, axis=-1) * np.linalg.norm(dv, axis=-1)).reshape(-1)
        nominal = 1.0 / math.sqrt(camera.fu * camera.fv)
        ang = np.where(np.isfinite(ang) & (ang > 0) & valid, ang, nominal)
        self.center_angle = ang.astype(np.float32)
        if n == 1:
            self.sample_rays, self.sample_valid, self.sample_angle = (
                self.center_rays,
                self.center_valid,
                self.center_angle,
            )
        else:
            offs = (np.arange(n) + 0.5) / n - 0.5
            ov, ou = np.meshgrid(offs, offs, indexing="ij")
            sub = np.stack([ou.reshape(-1), ov.reshape(-1)], axis=-1)  # (n*n, 2)
            pix = (centres[:, None, :] + sub[None, :, :]).reshape(-1, 2)
            srays, svalid = camera.unproject(pix)
            srays = np.where(svalid[:, None], srays, 0.0)
            self.sample_rays = np.ascontiguousarray(srays.T, dtype=np.float32)
            self.sample_valid = np.asarray(svalid, dtype=bool)
            self.sample_angle = np.repeat(self.center_angle / np.float32(n), n * n)
        # Half-angle of the view cone (for culling planes): the widest of the rays actually cast.
        cz = np.concatenate([self.center_rays[2, self.center_valid], self.sample_rays[2, self.sample_valid]])
        self.cos_fov = float(cz.min()) if cz.size else 1.0
        # Vignetting factor per pixel: r = 1 at the farthest image corner from the principal point.
        corners = np.array([[-0.5, -0.5], [W - 0.5, -0.5], [-0.5, H - 0.5], [W - 0.5, H - 0.5]])
        rmax = float(np.max(np.hypot(corners[:, 0] - camera.cu, corners[:, 1] - camera.cv)))
        r2 = ((uu - camera.cu) ** 2 + (vv - camera.cv) ** 2) / rmax**2
        self.vignette = (1.0 - self.options.vignetting * r2).astype(np.float32)
        self._packed: tuple[World | Sequence[TexturedPlane], PackedWorld] | None = None

    def _pack(self, world: Scene) -> PackedWorld:
        if isinstance(world, PackedWorld):
            if not world.has_textures:
                raise RenderError("render: the PackedWorld was built with textures=False")
            return world
        if self._packed is None or self._packed[0] is not world:
            self._packed = (world, PackedWorld(world))
        return self._packed[1]

    def _cast(
        self, packed: PackedWorld, T_w_c: FloatArray, rays: F32, valid: NDArray[np.bool_]
    ) -> tuple[_Hits, F32]:
        R = T_w_c[:3, :3]
        # d_w = R_w_c d_c, component by component (no BLAS threads, see _dot)
        dirs = np.stack([_dot(R[k], rays[0], rays[1], rays[2]) for k in range(3)])
        hits = _intersect(packed, T_w_c[:3, 3], dirs, view_axis=T_w_c[:3, 2], cos_fov=self.cos_fov)
        if not np.all(valid):
            hits.plane[~valid] = -1
            hits.t[~valid] = np.inf
        return hits, dirs

    def render(
        self,
        world: Scene,
        T_w_c: ArrayLike,
        *,
        colour: bool = False,
        depth: bool = False,
        rng: np.random.Generator | None = None,
    ) -> RenderedView:
        """Render the view of the camera at pose ``T_w_c``: grey (or BGR with ``colour``) uint8, and
        with ``depth`` the z-depth and plane id of each pixel centre. ``rng`` draws the image noise."""
        opt = self.options
        if opt.noise_sigma > 0.0 and rng is None:
            raise RenderError("render: RenderOptions.noise_sigma > 0 needs an rng (np.random.Generator)")
        T = _pose(T_w_c, "T_w_c")
        packed = self._pack(world)
        H, W = self.shape
        hits, _ = self._cast(packed, T, self.sample_rays, self.sample_valid)
        hit_idx = np.flatnonzero(hits.plane >= 0)
        tex = _shade(packed, hits, hit_idx, self.sample_angle, opt.mipmap)
        p = hits.plane[hit_idx]
        nsub = opt.supersample**2
        if colour:
            flat = np.full((hits.t.size, 3), opt.background, dtype=np.float32)
            lo = packed.colour_lo[p]
            flat[hit_idx] = lo + (packed.colour_hi[p] - lo) * tex[:, None]
            img = flat.reshape(H, W, nsub, 3).mean(axis=2) if nsub > 1 else flat.reshape(H, W, 3)
            dn = img * (np.float32(255.0 * opt.gain) * self.vignette)[..., None]
        else:
            g = np.full(hits.t.size, opt.background, dtype=np.float32)
            lo1 = packed.luma_lo[p]
            g[hit_idx] = lo1 + (packed.luma_hi[p] - lo1) * tex
            g2 = g.reshape(H, W, nsub).mean(axis=2) if nsub > 1 else g.reshape(H, W)
            dn = g2 * (np.float32(255.0 * opt.gain) * self.vignette)
        if opt.noise_sigma > 0.0:
            assert rng is not None
            dn = dn + np.float32(opt.noise_sigma) * rng.standard_normal(dn.shape, dtype=np.float32)
        image = np.clip(np.rint(dn), 0, 255).astype(np.uint8)
        if not depth:
            return RenderedView(image)
        if nsub > 1:
            hits, _ = self._cast(packed, T, self.center_rays, self.center_valid)
        return RenderedView(image, self._depth(packed, T, hits.plane).reshape(H, W), hits.plane.reshape(H, W))

    def _depth(self, packed: PackedWorld, T_w_c: FloatArray, plane: NDArray[np.int32]) -> FloatArray:
        """z-depth of the pixel-centre rays on their planes, re-intersected in float64 (the float32
        distance of the search is good to ~1e-7 relative; depth images deserve better)."""
        ok = np.flatnonzero(plane >= 0)
        p = plane[ok]
        n = packed.normal[p]
        side = np.einsum("ij,ij->i", n, T_w_c[:3, 3] - packed.origin[p])
        d_c = self.center_rays_f64[:, ok]
        n_c = np.einsum("ij,jk->ik", n, T_w_c[:3, :3])  # plane normals in the camera frame (no BLAS)
        denom = np.einsum("ij,ji->i", n_c, d_c)
        z = np.zeros(plane.shape[0])
        z[ok] = -side / denom * d_c[2]
        return z


def render_stereo(
    left: CameraRenderer,
    right: CameraRenderer,
    world: Scene,
    T_w_b: ArrayLike,
    T_b_c0: ArrayLike,
    T_b_c1: ArrayLike,
    *,
    colour: bool = False,
    rng: np.random.Generator | None = None,
) -> tuple[RenderedView, RenderedView]:
    """A synchronous stereo pair of the body at ``T_w_b``: cam i at ``T_w_b @ T_b_ci``."""
    Twb = _pose(T_w_b, "T_w_b")
    packed = world if isinstance(world, PackedWorld) else left._pack(world)
    v0 = left.render(packed, Twb @ _pose(T_b_c0, "T_b_c0"), colour=colour, rng=rng)
    v1 = right.render(packed, Twb @ _pose(T_b_c1, "T_b_c1"), colour=colour, rng=rng)
    return v0, v1


def depth_to_png16(depth_m: ArrayLike, depth_scale: float) -> NDArray[np.uint16]:
    """16-bit depth image: round(depth x depth_scale); 0 where the depth is invalid (<= 0, not finite)
    or does not fit in 16 bits (beyond 65535 / depth_scale metres)."""
    if not (math.isfinite(depth_scale) and depth_scale > 0.0):
        raise RenderError(f"depth_scale must be > 0 (units per metre), got {depth_scale}")
    d = np.asarray(depth_m, dtype=np.float64)
    with np.errstate(invalid="ignore"):
        q = np.rint(d * depth_scale)
        ok = np.isfinite(q) & (q >= 1) & (q <= 65535)
    return np.where(ok, q, 0).astype(np.uint16)
