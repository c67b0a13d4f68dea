"""A textured synthetic room (walls, floor, ceiling, boxes) and its exact renderer.

World frame ``W``: z up, the room is the axis-aligned box ``[room_lo, room_hi]``
[m] seen from inside; boxes are axis-aligned solids standing inside it.

Rendering is per pixel through the real camera model, distortion included: the
unit ray of every (distorted) pixel centre is computed once per camera
(``CameraModel.unproject``), rotated into W per frame and intersected with the
room (ray-exit of a box) and the boxes (slab test, only inside each box's
projected bounding rectangle). The hit point's face coordinates index a texture
atlas, sampled by ``cv2.remap`` with trilinear mipmapping (the mip level follows
each pixel's footprint on the surface), which anti-aliases the textures.

Textures are procedural, seeded and unique per face (never periodic): a smooth
illumination field, random rectangles, rotated rectangles, discs and bars at
several scales, fine grain, plus a few high-contrast 2x2 checker markers at
known positions (:attr:`Scene.markers_W`) for ground-truth tests.
Texel ``(i, j)`` of a face covers ``u in [u0 + j h, u0 + (j + 1) h]``, so a
texture edge between texels lies exactly at ``u0 + j h`` in W.

Pixel convention: OpenCV's (pixel centres at integer coordinates), the same as
:meth:`vio.types.CameraModel.project`.
"""

from __future__ import annotations

import enum
import functools
from dataclasses import dataclass

import cv2
import numpy as np

from vio.types import CameraModel

MIP_LEVELS = 4  # levels 0..MIP_LEVELS-1
_PAD = 24  # reflected padding around each face texture [texels]; > mip support
_LEVEL_BIAS = -0.25  # slightly sharp mip selection


@dataclass(frozen=True)
class Box:
    """An axis-aligned box [m] in W: ``lo`` (3,) min corner, ``hi`` (3,) max corner."""

    lo: tuple[float, float, float]
    hi: tuple[float, float, float]


@dataclass(frozen=True)
class Face:
    """One axis-aligned textured rectangle.

    Attributes:
        axis: normal axis k (0 x, 1 y, 2 z); the face lies in the plane p_k = value [m].
        value: plane offset [m].
        normal_sign: +1 if the visible side faces +e_k, else -1.
        u_range, v_range: extents along axes (k+1)%3 and (k+2)%3 [m].
        atlas_xy: level-0 atlas position of texel (0, 0) [texels].
        size: (nu, nv) texture size [texels].
        solid: index of the box it belongs to, -1 for the room.
    """

    axis: int
    value: float
    normal_sign: int
    u_range: tuple[float, float]
    v_range: tuple[float, float]
    atlas_xy: tuple[int, int] = (0, 0)
    size: tuple[int, int] = (0, 0)
    solid: int = -1

    @property
    def area_m2(self) -> float:
        return (self.u_range[1] - self.u_range[0]) * (self.v_range[1] - self.v_range[0])


def _camera_key(cam: CameraModel) -> tuple:
    return (cam.width, cam.height, cam.fx, cam.fy, cam.cx, cam.cy, cam.distortion_model, cam.distortion)


def _value_noise(rng: np.random.Generator, shape: tuple[int, int], cell: float) -> np.ndarray:
    """Smooth random field in [-1, 1] of (rows, cols) ``shape`` with feature size ``cell`` [texels]."""
    gh, gw = max(2, int(shape[0] / cell) + 2), max(2, int(shape[1] / cell) + 2)
    g = rng.uniform(-1.0, 1.0, (gh, gw)).astype(np.float32)
    return cv2.resize(g, (shape[1], shape[0]), interpolation=cv2.INTER_CUBIC)


class SurfaceStyle(enum.Enum):
    """Texture families: what kind of surface a face looks like."""

    WALL = "wall"  # mid-grey paint with posters, panels, pictures and small clutter
    FLOOR = "floor"  # darker, large mats and rugs, scattered objects
    CEILING = "ceiling"  # bright, large panels and fixtures, sparse detail
    BOX = "box"  # crates and cartons: labels, tape, prints


# base grey range, then densities per m^2 of: large panels, medium rectangles, discs, bars, small marks
_STYLE = {
    SurfaceStyle.WALL: ((110, 165), 0.6, 6.0, 2.0, 2.0, 25.0),
    SurfaceStyle.FLOOR: ((60, 105), 0.5, 4.0, 1.5, 1.5, 18.0),
    SurfaceStyle.CEILING: ((170, 210), 0.8, 2.5, 1.0, 1.0, 6.0),
    SurfaceStyle.BOX: ((95, 150), 1.5, 8.0, 2.0, 3.0, 30.0),
}


def make_texture(
    rng: np.random.Generator, nu: int, nv: int, texel_m: float, brightness: float = 1.0,
    style: SurfaceStyle = SurfaceStyle.WALL,
) -> np.ndarray:
    """A unique, non-periodic, corner-rich (nv, nu) uint8 texture for a face.

    Args:
        rng: this face's random stream.
        nu, nv: size [texels]; texel_m: texel edge [m]; brightness: face shading factor.
        style: surface family (densities and grey levels).
    """
    area = nu * nv * texel_m * texel_m
    (g0, g1), d_large, d_med, d_disc, d_bar, d_small = _STYLE[style]
    base = rng.uniform(g0, g1)
    img = np.full((nv, nu), base, np.float32)
    img += 25.0 * _value_noise(rng, (nv, nu), 0.8 / texel_m)
    canvas = np.clip(img, 0, 255).astype(np.uint8)

    def rect(count: int, smin: float, smax: float, rotated_frac: float, contrast: float) -> None:
        for _ in range(count):
            w, h = rng.uniform(smin, smax, 2) / texel_m
            cx, cy = rng.uniform(0, nu), rng.uniform(0, nv)
            col = float(np.clip(base + rng.uniform(-1, 1) * contrast, 5, 250))
            if rng.uniform() < rotated_frac:
                box = cv2.boxPoints(((cx, cy), (w, h), rng.uniform(0, 90)))
                cv2.fillPoly(canvas, [np.round(box * 16).astype(np.int32)], col, cv2.LINE_AA, shift=4)
            else:
                p0 = (int(round(cx - w / 2)), int(round(cy - h / 2)))
                p1 = (int(round(cx + w / 2)), int(round(cy + h / 2)))
                cv2.rectangle(canvas, p0, p1, col, -1)

    def discs(count: int, rmin: float, rmax: float, contrast: float) -> None:
        for _ in range(count):
            r = rng.uniform(rmin, rmax) / texel_m
            c = (int(rng.uniform(0, nu) * 16), int(rng.uniform(0, nv) * 16))
            col = float(np.clip(base + rng.uniform(-1, 1) * contrast, 5, 250))
            cv2.circle(canvas, c, int(r * 16), col, -1, cv2.LINE_AA, shift=4)

    def bars(count: int, lmin: float, lmax: float, contrast: float) -> None:
        for _ in range(count):
            length = rng.uniform(lmin, lmax) / texel_m
            ang = rng.uniform(0, np.pi)
            cx, cy = rng.uniform(0, nu), rng.uniform(0, nv)
            dx, dy = 0.5 * length * np.cos(ang), 0.5 * length * np.sin(ang)
            th = max(1, int(rng.uniform(0.006, 0.02) / texel_m))
            col = float(np.clip(base + rng.uniform(-1, 1) * contrast, 5, 250))
            p0 = (int((cx - dx) * 16), int((cy - dy) * 16))
            p1 = (int((cx + dx) * 16), int((cy + dy) * 16))
            cv2.line(canvas, p0, p1, col, th, cv2.LINE_AA, shift=4)

    # Large "posters"/panels, then medium and small detail on top (multi-scale, random).
    rect(max(1, int(area * d_large)), 0.25, 1.2, 0.15, 80)
    rect(max(1, int(area * d_med)), 0.05, 0.25, 0.3, 110)
    discs(max(1, int(area * d_disc)), 0.03, 0.15, 100)
    bars(max(1, int(area * d_bar)), 0.1, 0.6, 110)
    rect(max(1, int(area * d_small)), 0.015, 0.06, 0.3, 120)
    out = canvas.astype(np.float32)
    out += rng.normal(0.0, 4.0, out.shape).astype(np.float32)  # fine grain (paint, paper)
    out = cv2.GaussianBlur(out, (3, 3), 0.5)
    light = 1.0 + 0.18 * _value_noise(rng, (nv, nu), 1.5 / texel_m)  # uneven illumination
    out = out * (light * brightness)
    return np.clip(out, 0, 255).astype(np.uint8)


def _paint_marker(tex: np.ndarray, col: int, row: int, n: int) -> None:
    """A 2x2 checker of n-texel squares whose centre corner is the texel corner (col, row),
    inside a light quiet zone of n/2 texels."""
    q = n // 2
    tex[row - n - q : row + n + q, col - n - q : col + n + q] = 200
    tex[row - n : row, col - n : col] = 15
    tex[row : row + n, col : col + n] = 15
    tex[row - n : row, col : col + n] = 235
    tex[row : row + n, col - n : col] = 235


class Scene:
    """A textured room with boxes, rendered exactly through a distorted camera.

    Args:
        room_lo, room_hi: (3,) room corners in W [m] (z is up).
        boxes: solids inside the room.
        seed: texture seed (each face gets its own stream).
        texel_m: texture resolution [m per texel].
        markers_per_wall: checker markers painted on each wall.
    """

    def __init__(
        self,
        room_lo: tuple[float, float, float],
        room_hi: tuple[float, float, float],
        boxes: tuple[Box, ...] = (),
        *,
        seed: int = 0,
        texel_m: float = 0.004,
        markers_per_wall: int = 6,
    ) -> None:
        self.room_lo = np.asarray(room_lo, dtype=np.float64)
        self.room_hi = np.asarray(room_hi, dtype=np.float64)
        self.boxes = tuple(boxes)
        self.texel_m = float(texel_m)
        self._cams: dict[tuple, _Workspace] = {}
        faces: list[Face] = []
        lo, hi = self.room_lo, self.room_hi
        for k in range(3):
            ua, va = (k + 1) % 3, (k + 2) % 3
            for side in (0, 1):  # room face at lo (seen from +), at hi (seen from -)
                faces.append(Face(k, float(lo[k] if side == 0 else hi[k]), 1 if side == 0 else -1,
                                  (float(lo[ua]), float(hi[ua])), (float(lo[va]), float(hi[va]))))
        for j, b in enumerate(self.boxes):
            blo, bhi = np.asarray(b.lo, float), np.asarray(b.hi, float)
            for k in range(3):
                ua, va = (k + 1) % 3, (k + 2) % 3
                for side in (0, 1):  # box face at lo (seen from -), at hi (seen from +)
                    faces.append(Face(k, float(blo[k] if side == 0 else bhi[k]), -1 if side == 0 else 1,
                                      (float(blo[ua]), float(bhi[ua])), (float(blo[va]), float(bhi[va])), solid=j))
        self._build_atlas(faces, np.random.SeedSequence(seed), markers_per_wall)

    # ------------------------------------------------------------------ construction
    def _build_atlas(self, faces: list[Face], ss: np.random.SeedSequence, markers_per_wall: int) -> None:
        h = self.texel_m
        unit = 1 << (MIP_LEVELS - 1)
        sizes = [(int(np.ceil((f.u_range[1] - f.u_range[0]) / h)), int(np.ceil((f.v_range[1] - f.v_range[0]) / h))) for f in faces]
        total = sum((nu + 2 * _PAD) * (nv + 2 * _PAD) for nu, nv in sizes)
        width = max(max(nu for nu, _ in sizes) + 2 * _PAD, int(np.sqrt(total) * 1.05))
        width = -(-width // unit) * unit
        # Shelf packing, tallest first.
        order = sorted(range(len(faces)), key=lambda i: -sizes[i][1])
        pos: dict[int, tuple[int, int]] = {}
        x = y = shelf = 0
        for i in order:
            wu, wv = sizes[i][0] + 2 * _PAD, sizes[i][1] + 2 * _PAD
            wu = -(-wu // unit) * unit
            if x + wu > width:
                x, y, shelf = 0, y + shelf, 0
            pos[i] = (x + _PAD, y + _PAD)
            x += wu
            shelf = max(shelf, -(-wv // unit) * unit)
        height = -(-(y + shelf) // unit) * unit
        atlas = np.zeros((height, width), np.uint8)
        streams = ss.spawn(len(faces) + 1)
        markers: list[np.ndarray] = []
        marker_normals: list[np.ndarray] = []
        # Per-face shading: light from above, walls differ a little, boxes brighter/darker.
        for i, f in enumerate(faces):
            rng = np.random.default_rng(streams[i])
            nu, nv = sizes[i]
            if f.axis == 2:
                bright = 1.0 if f.solid < 0 else (1.05 if f.normal_sign > 0 else 0.5)
            else:
                bright = rng.uniform(0.8, 1.0) if f.solid < 0 else rng.uniform(0.65, 1.0)
            if f.solid >= 0:
                style = SurfaceStyle.BOX
            elif f.axis == 2:
                style = SurfaceStyle.FLOOR if f.normal_sign > 0 else SurfaceStyle.CEILING
            else:
                style = SurfaceStyle.WALL
            tex = make_texture(rng, nu, nv, h, bright, style)
            if f.solid < 0 and f.axis != 2 and markers_per_wall > 0:
                n = max(4, int(round(0.06 / h)))  # 6 cm checker squares
                zr = (0.5, min(2.5, self.room_hi[2] - self.room_lo[2] - 0.3))
                for _ in range(markers_per_wall):
                    # along the wall anywhere, height above the floor within zr [m]
                    m = 2 * n
                    cu = int(rng.integers(m, max(m + 1, nu - m)))
                    cv = int(rng.integers(m, max(m + 1, nv - m)))
                    zc = int(round((self.room_lo[2] + rng.uniform(*zr) - (f.u_range[0] if f.axis == 1 else f.v_range[0])) / h))
                    col, row = (zc, cv) if f.axis == 1 else (cu, zc)
                    _paint_marker(tex, col, row, n)
                    p = np.zeros(3)
                    p[f.axis] = f.value
                    p[(f.axis + 1) % 3] = f.u_range[0] + col * h
                    p[(f.axis + 2) % 3] = f.v_range[0] + row * h
                    markers.append(p)
                    nrm = np.zeros(3)
                    nrm[f.axis] = f.normal_sign
                    marker_normals.append(nrm)
            ax, ay = pos[i]
            padded = cv2.copyMakeBorder(tex, _PAD, _PAD, _PAD, _PAD, cv2.BORDER_REFLECT_101)
            atlas[ay - _PAD : ay + nv + _PAD, ax - _PAD : ax + nu + _PAD] = padded
            faces[i] = Face(f.axis, f.value, f.normal_sign, f.u_range, f.v_range, (ax, ay), (nu, nv), f.solid)
        self.faces: tuple[Face, ...] = tuple(faces)
        self.markers_W = np.array(markers).reshape(-1, 3)
        self.marker_normals_W = np.array(marker_normals).reshape(-1, 3)
        # Mip atlas: level 0 at (0, 0), level l >= 1 at (width, sum of the heights of levels 1..l-1).
        levels = [atlas]
        for _ in range(1, MIP_LEVELS):
            levels.append(cv2.pyrDown(levels[-1]))
        mip = np.zeros((height, width + width // 2), np.uint8)
        mip[:height, :width] = atlas
        offs = [(0.0, 0.0)]
        oy = 0
        for lv in levels[1:]:
            mip[oy : oy + lv.shape[0], width : width + lv.shape[1]] = lv
            offs.append((float(width), float(oy)))
            oy += lv.shape[0]
        self._mip = mip
        self._mip_off = np.array(offs, np.float32)  # (L, 2)
        # Per-face tables for the per-pixel pass.
        nf = len(self.faces)
        self._f_axis = np.array([f.axis for f in self.faces], np.uint8)
        inv_h = 1.0 / h
        self._f_ax = np.array([f.atlas_xy[0] - f.u_range[0] * inv_h - 0.5 for f in self.faces], np.float32)
        self._f_ay = np.array([f.atlas_xy[1] - f.v_range[0] * inv_h - 0.5 for f in self.faces], np.float32)
        if nf > 255:
            raise ValueError("scene: at most 255 faces")

        def lut(values: np.ndarray, dtype: type) -> np.ndarray:
            out = np.zeros(256, dtype)
            out[: len(values)] = values
            return out

        self._lut_axis = lut(self._f_axis, np.uint8)
        self._lut_ax = lut(self._f_ax, np.float32)
        self._lut_ay = lut(self._f_ay, np.float32)
        self._lut_scale = lut(np.array([2.0**-l for l in range(MIP_LEVELS)]), np.float32)
        self._lut_offx = lut(self._mip_off[:, 0], np.float32)
        self._lut_offy = lut(self._mip_off[:, 1], np.float32)

    # ------------------------------------------------------------------ factories
    @classmethod
    def default_room(cls, seed: int = 0, texel_m: float = 0.004) -> "Scene":
        """The default 10 x 8 x 3.2 m room with 6 boxes near the walls (clear of the default flight)."""
        rng = np.random.default_rng(np.random.SeedSequence([seed, 7]))
        lo, hi = (-5.0, -4.0, 0.0), (5.0, 4.0, 3.2)
        keep_out = (2.6, 2.1)  # the default flight stays within |x| < 2.2, |y| < 1.7
        return cls(lo, hi, _place_boxes(rng, lo, hi, keep_out, 6), seed=seed, texel_m=texel_m)

    @classmethod
    def enclosing(cls, p_W: np.ndarray, seed: int = 0, margin_m: float = 2.5, texel_m: float = 0.004) -> "Scene":
        """A room enclosing the positions ``p_W`` (N, 3) [m] with ``margin_m`` around them.

        The floor is 0.4 m below the lowest position, the ceiling 1.6 m above the
        highest; boxes are placed at least 0.8 m (horizontally) from every position.
        """
        p_W = np.asarray(p_W, dtype=np.float64).reshape(-1, 3)
        pmin, pmax = p_W.min(0), p_W.max(0)
        lo = (pmin[0] - margin_m, pmin[1] - margin_m, pmin[2] - 0.4)
        hi = (pmax[0] + margin_m, pmax[1] + margin_m, max(pmax[2] + 1.6, pmin[2] + 2.6))
        rng = np.random.default_rng(np.random.SeedSequence([seed, 7]))
        boxes = _place_boxes(rng, lo, hi, None, 6, avoid_xy=p_W[:, :2])
        return cls(lo, hi, boxes, seed=seed, texel_m=texel_m)

    def surface_mesh(self) -> tuple[np.ndarray, np.ndarray]:
        """The exact geometry as triangles (:func:`vio.datasets.scene_mesh.box_room_mesh`, W, metres)."""
        from vio.datasets.scene_mesh import box_room_mesh

        return box_room_mesh(self.room_lo, self.room_hi, self.boxes)

    # ------------------------------------------------------------------ queries
    def sample_points(self, n: int, rng: np.random.Generator) -> np.ndarray:
        """(n, 3) points [m] in W uniformly on the visible surfaces (room inside, box outsides).

        Points of the floor under a box and box faces resting on the floor are excluded.
        """
        faces = [f for f in self.faces if not (f.solid >= 0 and f.axis == 2 and f.normal_sign < 0
                                               and abs(f.value - self.room_lo[2]) < 1e-9)]
        area = np.array([f.area_m2 for f in faces])
        out = np.zeros((0, 3))
        while len(out) < n:
            m = 2 * (n - len(out)) + 16
            idx = rng.choice(len(faces), size=m, p=area / area.sum())
            pts = np.zeros((m, 3))
            for i, f in enumerate(faces):
                sel = idx == i
                c = int(sel.sum())
                if c == 0:
                    continue
                pts[sel, f.axis] = f.value
                pts[sel, (f.axis + 1) % 3] = rng.uniform(*f.u_range, c)
                pts[sel, (f.axis + 2) % 3] = rng.uniform(*f.v_range, c)
            ok = np.ones(m, bool)
            for b in self.boxes:
                blo, bhi = np.asarray(b.lo) - 1e-9, np.asarray(b.hi) + 1e-9
                inside = np.all((pts > blo) & (pts < bhi), axis=1)
                on_surface = np.any((np.abs(pts - blo) < 2e-9) | (np.abs(pts - bhi) < 2e-9), axis=1)
                strictly = np.all((pts > blo + 2e-9) & (pts < bhi - 2e-9), axis=1)
                # floor/wall points covered by a box footprint: inside the box's closed volume but not on its faces
                ok &= ~(inside & (strictly | ~on_surface))
                under = (np.abs(pts[:, 2] - self.room_lo[2]) < 1e-9) & np.all(
                    (pts[:, :2] > np.asarray(b.lo)[:2]) & (pts[:, :2] < np.asarray(b.hi)[:2]), axis=1)
                ok &= ~under
            out = np.vstack([out, pts[ok]])
        return out[:n]

    def depth(self, T_W_C: np.ndarray, camera: CameraModel) -> np.ndarray:
        """(H, W) float32 ray length [m] from the optical centre to the first surface, per pixel."""
        ws = self._workspace(camera)
        self._trace(np.asarray(T_W_C, dtype=np.float64), camera, ws)
        return ws.t.copy()

    def face_ids(self, T_W_C: np.ndarray, camera: CameraModel) -> np.ndarray:
        """(H, W) uint8 index into :attr:`faces` of the surface seen by each pixel."""
        ws = self._workspace(camera)
        self._trace(np.asarray(T_W_C, dtype=np.float64), camera, ws)
        return ws.fid.copy()

    def render(self, T_W_C: np.ndarray, camera: CameraModel) -> np.ndarray:
        """Ideal (noise-free) (H, W) uint8 image of the scene from camera pose ``T_W_C`` (4, 4) [m]."""
        return cv2.convertScaleAbs(self.render_float(T_W_C, camera))

    def render_float(self, T_W_C: np.ndarray, camera: CameraModel, antialias: bool = True) -> np.ndarray:
        """Ideal (H, W) float32 image in [0, 255] (see :meth:`render`); a new array.

        With ``antialias``, pixels on a geometric edge (a neighbour sees another face)
        are re-rendered as the mean of a 2x2 grid of sub-pixel rays.
        """
        T = np.asarray(T_W_C, dtype=np.float64)
        ws = self._workspace(camera)
        self._trace(T, camera, ws)
        out = self._shade(ws)
        if antialias:
            self._antialias_edges(T, camera, ws, out)
        return out

    def _antialias_edges(self, T: np.ndarray, camera: CameraModel, ws: "_Workspace", out: np.ndarray) -> None:
        fid = ws.fid
        # a pixel is on an edge if a 4-neighbour sees another face (max != min over the cross)
        cross = cv2.getStructuringElement(cv2.MORPH_CROSS, (3, 3))
        edge = cv2.compare(cv2.dilate(fid, cross), cv2.erode(fid, cross), cv2.CMP_NE)
        vs, us = np.nonzero(edge)
        m = len(vs)
        if m == 0:
            return
        H, W = fid.shape
        rays = ws.rays
        sub = np.empty((len(_AA_OFFSETS), m, 3), np.float32)
        for i, (du, dv_) in enumerate(_AA_OFFSETS):
            # bilinear interpolation of the pixel-centre rays (distortion is smooth at this scale)
            u2 = np.clip(us + (1 if du > 0 else -1), 0, W - 1)
            v2 = np.clip(vs + (1 if dv_ > 0 else -1), 0, H - 1)
            a, b = abs(du), abs(dv_)
            r = ((1 - a) * (1 - b)) * rays[vs, us] + (a * (1 - b)) * rays[vs, u2] + ((1 - a) * b) * rays[v2, us] + (a * b) * rays[v2, u2]
            sub[i] = r / np.linalg.norm(r, axis=1, keepdims=True)
        n = len(_AA_OFFSETS) * m
        rows = -(-n // 256)  # 2-D blocks: cv2.remap needs both sides < 32767
        flat = np.empty((rows * 256, 3), np.float32)
        flat[:n] = sub.reshape(-1, 3)
        flat[n:] = flat[0]
        pix = np.empty(rows * 256, np.float32)
        pix[:n] = np.tile(0.5 * ws.pix_angle[vs, us], len(_AA_OFFSETS))
        pix[n:] = pix[0]
        sw = _Workspace(flat.reshape(rows, 256, 3), pix.reshape(rows, 256), None, len(self.boxes))
        self._trace(T, camera, sw)
        vals = self._shade(sw).reshape(-1)[:n].reshape(len(_AA_OFFSETS), m).mean(axis=0)
        out[vs, us] = vals

    # ------------------------------------------------------------------ rendering
    def camera_rays(self, camera: CameraModel) -> "_Workspace":
        """Per-camera precomputed rays and work buffers (built on first use)."""
        return self._workspace(camera)

    def _workspace(self, camera: CameraModel) -> "_Workspace":
        key = _camera_key(camera)
        ws = self._cams.get(key)
        if ws is None:
            if len(self.boxes) > len(_BOX_LUTS):
                raise ValueError(f"scene: at most {len(_BOX_LUTS)} boxes")
            ws = _Workspace.for_camera(camera, len(self.boxes))
            self._cams[key] = ws
        return ws

    def _trace(self, T: np.ndarray, camera: CameraModel, ws: "_Workspace") -> None:
        """Fill ws.t (ray length [m]), ws.fid (face index) and ws.d* (world ray directions)."""
        R = T[:3, :3]
        o = T[:3, 3]
        ws.o = o
        d = (ws.dx, ws.dy, ws.dz)
        inv = (ws.ix, ws.iy, ws.iz)
        r = (ws.rx, ws.ry, ws.rz)
        for k in range(3):
            np.multiply(r[0], float(R[k, 0]), out=d[k])
            np.multiply(r[1], float(R[k, 1]), out=ws.a)
            np.add(d[k], ws.a, out=d[k])
            np.multiply(r[2], float(R[k, 2]), out=ws.a)
            np.add(d[k], ws.a, out=d[k])
            with np.errstate(divide="ignore"):
                np.divide(1.0, d[k], out=inv[k])
        # Room: exit distance along each axis; the smallest one is the wall hit.
        tk = (ws.tx, ws.ty, ws.tz)
        for k in range(3):
            np.multiply(inv[k], float(self.room_lo[k] - o[k]), out=ws.a)
            np.multiply(inv[k], float(self.room_hi[k] - o[k]), out=ws.b)
            np.maximum(ws.a, ws.b, out=tk[k])
        np.minimum(ws.ty, ws.tz, out=ws.a)
        np.minimum(ws.tx, ws.a, out=ws.t)
        # code bits: 1 = x is the exit axis, 2 = y beats z, 4/8/16 = positive dx/dy/dz
        code = ws.code
        np.less_equal(ws.tx, ws.a, out=ws.m0)
        np.less_equal(ws.ty, ws.tz, out=ws.m1)
        np.copyto(code, ws.m0.view(np.uint8))
        self._code_add(ws, ws.m1, 1)
        for k in range(3):
            np.greater(d[k], 0, out=ws.m1)
            self._code_add(ws, ws.m1, 2 + k)
        cv2.LUT(code, _ROOM_LUT, dst=ws.fid)
        # Boxes (the camera must be outside every box).
        for j, b in enumerate(self.boxes):
            roi = self._box_roi(b, T, camera, ws) if ws.fov_xy is not None else (slice(None), slice(None))
            if roi is None:
                continue
            ys, xs = roi
            tmin = (ws.tx[ys, xs], ws.ty[ys, xs], ws.tz[ys, xs])
            tmax = (ws.bx[ys, xs], ws.by[ys, xs], ws.bz[ys, xs])
            a, c = ws.a[ys, xs], ws.b[ys, xs]
            for k in range(3):
                ik = inv[k][ys, xs]
                np.multiply(ik, float(b.lo[k] - o[k]), out=a)
                np.multiply(ik, float(b.hi[k] - o[k]), out=c)
                np.minimum(a, c, out=tmin[k])
                np.maximum(a, c, out=tmax[k])
            tnear, tfar = a, c
            np.maximum(tmin[1], tmin[2], out=tfar)  # temporarily max(tmin_y, tmin_z)
            m0, m1, m2 = ws.m0[ys, xs], ws.m1[ys, xs], ws.m2[ys, xs]
            np.greater_equal(tmin[0], tfar, out=m0)  # x is the entry axis
            np.maximum(tmin[0], tfar, out=tnear)
            np.greater_equal(tmin[1], tmin[2], out=m1)  # y beats z
            np.minimum(tmax[0], tmax[1], out=tfar)
            np.minimum(tfar, tmax[2], out=tfar)
            hit = m2
            np.less_equal(tnear, tfar, out=hit)
            tv = ws.t[ys, xs]
            hit &= tnear > 0
            hit &= tnear < tv
            if not hit.any():
                continue
            cd = ws.code[ys, xs]
            np.copyto(cd, m0.view(np.uint8))
            cd += m1.view(np.uint8) << 1
            for k in range(3):
                cd += (d[k][ys, xs] < 0).view(np.uint8) << (2 + k)
            fj = cv2.LUT(np.ascontiguousarray(cd), ws.box_luts[j])
            np.copyto(tv, tnear, where=hit)
            np.copyto(ws.fid[ys, xs], fj, where=hit)

    @staticmethod
    def _code_add(ws: "_Workspace", mask: np.ndarray, bit: int) -> None:
        np.left_shift(mask.view(np.uint8), bit, out=ws.tmp8)
        ws.code += ws.tmp8

    def _box_roi(self, b: Box, T_W_C: np.ndarray, camera: CameraModel, ws: "_Workspace"):
        corners = np.array([[x, y, z] for x in (b.lo[0], b.hi[0]) for y in (b.lo[1], b.hi[1]) for z in (b.lo[2], b.hi[2])])
        R, o = T_W_C[:3, :3], T_W_C[:3, 3]
        pc = (corners - o) @ R
        near = 1e-2
        front = pc[:, 2] > near
        if not front.any():
            return None
        if not front.all():  # clip the 12 edges at the near plane
            pts = [pc[front]]
            for i in range(8):
                for bit in (1, 2, 4):
                    j = i | bit
                    if j != i and front[i] != front[j]:
                        a, c = pc[i], pc[j]
                        s = (near - a[2]) / (c[2] - a[2])
                        pts.append((a + s * (c - a))[None])
            pc = np.vstack(pts)
        xy = pc[:, :2] / pc[:, 2:3]
        x0, x1, y0, y1 = ws.fov_xy
        bx0, by0 = xy.min(0)
        bx1, by1 = xy.max(0)
        if bx1 < x0 or bx0 > x1 or by1 < y0 or by0 > y1:
            return None
        bx0, bx1, by0, by1 = max(bx0, x0), min(bx1, x1), max(by0, y0), min(by1, y1)
        s = np.linspace(0.0, 1.0, 33)
        edge = np.concatenate([
            np.stack([bx0 + (bx1 - bx0) * s, np.full_like(s, by0)], 1),
            np.stack([bx0 + (bx1 - bx0) * s, np.full_like(s, by1)], 1),
            np.stack([np.full_like(s, bx0), by0 + (by1 - by0) * s], 1),
            np.stack([np.full_like(s, bx1), by0 + (by1 - by0) * s], 1),
        ])
        uv = camera.distort_normalized(edge)
        u0 = int(max(0, np.floor(uv[:, 0].min()) - 2))
        u1 = int(min(camera.width, np.ceil(uv[:, 0].max()) + 3))
        v0 = int(max(0, np.floor(uv[:, 1].min()) - 2))
        v1 = int(min(camera.height, np.ceil(uv[:, 1].max()) + 3))
        if u1 <= u0 or v1 <= v0:
            return None
        return (slice(v0, v1), slice(u0, u1))

    def _shade(self, ws: "_Workspace") -> np.ndarray:
        """Texture lookup with trilinear mipmapping for the traced rays in ``ws``."""
        o = ws.o
        t = ws.t
        cv2.LUT(ws.fid, self._lut_axis, dst=ws.code)  # 0, 1, 2 = face normal axis
        np.equal(ws.code, 0, out=ws.m0)
        np.equal(ws.code, 1, out=ws.m1)
        px, py, pz = ws.tx, ws.ty, ws.tz
        for k, (pk, dk) in enumerate(((px, ws.dx), (py, ws.dy), (pz, ws.dz))):
            np.multiply(t, dk, out=pk)
            pk += float(o[k])
        u, v, dn = ws.a, ws.b, ws.bx
        # u = p[(k+1)%3], v = p[(k+2)%3], dn = d[k] for the face normal axis k
        m0, m1 = ws.m0.view(np.uint8), ws.m1.view(np.uint8)
        np.copyto(u, px)
        cv2.copyTo(pz, m1, u)
        cv2.copyTo(py, m0, u)
        np.copyto(v, py)
        cv2.copyTo(px, m1, v)
        cv2.copyTo(pz, m0, v)
        np.copyto(dn, ws.dz)
        cv2.copyTo(ws.dy, m1, dn)
        cv2.copyTo(ws.dx, m0, dn)
        inv_h = 1.0 / self.texel_m
        x0, y0 = ws.by, ws.bz
        cv2.LUT(ws.fid, self._lut_ax, dst=x0)
        cv2.LUT(ws.fid, self._lut_ay, dst=y0)
        u *= inv_h
        x0 += u
        v *= inv_h
        y0 += v
        # Footprint [texels] -> mip level: log2(t * pixel angle / (h |cos|)), trilinear.
        np.abs(dn, out=dn)
        np.maximum(dn, 1e-3, out=dn)
        lev = ws.tx
        np.multiply(t, ws.pix_angle, out=lev)
        lev /= dn
        np.maximum(lev, 1e-6, out=lev)
        cv2.log(lev, dst=lev)
        lev *= 1.0 / np.log(2.0)
        lev += _LEVEL_BIAS + np.log2(inv_h)
        np.clip(lev, 0.0, MIP_LEVELS - 1.0, out=lev)
        l0 = ws.code
        np.copyto(l0, lev, casting="unsafe")  # floor (lev >= 0)
        np.minimum(l0, MIP_LEVELS - 2, out=l0)
        w = ws.ty
        np.subtract(lev, l0, out=w)
        s0, mx, my = ws.tz, ws.a, ws.b
        cv2.LUT(l0, self._lut_scale, dst=s0)
        out = np.empty_like(t)
        for step in (0, 1):
            if step == 1:
                l0 += 1
                s0 *= 0.5
            cv2.LUT(l0, self._lut_offx, dst=mx)
            cv2.LUT(l0, self._lut_offy, dst=my)
            np.multiply(x0, s0, out=ws.dn2)
            mx += ws.dn2
            np.multiply(y0, s0, out=ws.dn2)
            my += ws.dn2
            img = cv2.remap(self._mip, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
            if step == 0:
                np.copyto(out, img)
            else:
                np.copyto(ws.dn2, img)
                ws.dn2 -= out
                ws.dn2 *= w
                out += ws.dn2
        return out


# code (bits: 1 x-axis exit, 2 y beats z, 4/8/16 positive dx/dy/dz) -> room face id
_ROOM_LUT = np.zeros(256, np.uint8)
for _c in range(256):
    _k = 0 if _c & 1 else (1 if _c & 2 else 2)
    _ROOM_LUT[_c] = 2 * _k + (1 if _c & (4 << _k) else 0)


class _Workspace:
    """Rays of a set of pixels (or sub-pixel samples) and reusable work buffers of the same 2-D shape.

    ``rx, ry, rz``: unit ray components in the camera frame; ``pix_angle``: angular
    footprint of each sample [rad]; ``fov_xy``: normalised undistorted image box
    (None: no per-box region of interest, every box is tested on every ray).
    """

    def __init__(self, rays: np.ndarray, pix: np.ndarray, fov: tuple[float, float, float, float] | None,
                 n_boxes: int) -> None:
        shape = rays.shape[:2]
        self.rx, self.ry, self.rz = (np.ascontiguousarray(rays[..., k]) for k in range(3))
        self.pix_angle = pix
        self.fov_xy = fov
        f32 = lambda: np.empty(shape, np.float32)  # noqa: E731
        self.dx, self.dy, self.dz = f32(), f32(), f32()
        self.ix, self.iy, self.iz = f32(), f32(), f32()
        self.tx, self.ty, self.tz = f32(), f32(), f32()
        self.bx, self.by, self.bz = f32(), f32(), f32()
        self.a, self.b, self.t, self.dn2 = f32(), f32(), f32(), f32()
        self.m0, self.m1, self.m2 = (np.empty(shape, bool) for _ in range(3))
        self.code, self.tmp8, self.fid = (np.empty(shape, np.uint8) for _ in range(3))
        self.o = np.zeros(3)
        self.rays = rays  # (H, W, 3) float32, for sub-pixel interpolation
        # code (bits: 1 x entry axis, 2 y beats z, 4/8/16 negative dx/dy/dz) -> box face id
        self.box_luts = [_BOX_LUTS[j] for j in range(n_boxes)]

    @classmethod
    def for_camera(cls, camera: CameraModel, n_boxes: int) -> "_Workspace":
        rays, pix, fov = _precompute_rays(camera)
        return cls(rays, pix, fov, n_boxes)


_BOX_LUTS = []
for _j in range(41):
    _lut = np.zeros(256, np.uint8)
    for _c in range(256):
        _k = 0 if _c & 1 else (1 if _c & 2 else 2)
        _lut[_c] = 6 + 6 * _j + 2 * _k + (1 if _c & (4 << _k) else 0)
    _BOX_LUTS.append(_lut)

# 2x2 sub-pixel sample offsets [px] for edge anti-aliasing
_AA_OFFSETS = ((-0.25, -0.25), (0.25, -0.25), (-0.25, 0.25), (0.25, 0.25))


def _precompute_rays(camera: CameraModel) -> tuple[np.ndarray, np.ndarray, tuple[float, float, float, float]]:
    """Unit rays (H, W, 3) float32 of every pixel centre, pixel angular size (H, W) [rad], normalised FOV box.

    Cached per intrinsics (read-only arrays): rays in the camera frame do not depend on the extrinsics.
    """
    return _rays_for_intrinsics(_camera_key(camera))


@functools.lru_cache(maxsize=4)
def _rays_for_intrinsics(key: tuple) -> tuple[np.ndarray, np.ndarray, tuple[float, float, float, float]]:
    W, H, fx, fy, cx, cy, model, dist = key
    camera = CameraModel(W, H, fx, fy, cx, cy, model, dist)
    uu, vv = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    uv = np.stack([uu.ravel(), vv.ravel()], 1)
    rays = camera.unproject(uv).reshape(H, W, 3)  # fisheye: also the rays at and past 90 degrees off-axis
    # Angular pixel size: geometric mean of the angles to the right and lower neighbours.
    ax = np.arccos(np.clip(np.sum(rays[:, 1:] * rays[:, :-1], -1), -1, 1))
    ay = np.arccos(np.clip(np.sum(rays[1:] * rays[:-1], -1), -1, 1))
    ax = np.concatenate([ax, ax[:, -1:]], 1)
    ay = np.concatenate([ay, ay[-1:]], 0)
    pix = np.sqrt(ax * ay).astype(np.float32)
    if rays[..., 2].min() > 0.1:
        xyg = rays[..., :2] / rays[..., 2:3]
        fov = (float(xyg[..., 0].min()), float(xyg[..., 0].max()), float(xyg[..., 1].min()), float(xyg[..., 1].max()))
    else:  # a lens seeing ~85 degrees off-axis or more has no useful normalised-plane box: test boxes everywhere
        fov = None
    rays = rays.astype(np.float32)
    rays.setflags(write=False)
    pix.setflags(write=False)
    return rays, pix, fov


def _place_boxes(
    rng: np.random.Generator,
    lo: tuple[float, float, float],
    hi: tuple[float, float, float],
    keep_out_xy: tuple[float, float] | None,
    count: int,
    avoid_xy: np.ndarray | None = None,
) -> tuple[Box, ...]:
    """Random non-overlapping boxes on the floor, 0.3 m+ from the walls and out of the flight area."""
    boxes: list[Box] = []
    tries = 0
    while len(boxes) < count and tries < 2000:
        tries += 1
        sx, sy = rng.uniform(0.4, 1.1, 2)
        sz = rng.uniform(0.4, 1.8)
        x = rng.uniform(lo[0] + 0.3, hi[0] - 0.3 - sx)
        y = rng.uniform(lo[1] + 0.3, hi[1] - 0.3 - sy)
        blo = (x, y, lo[2])
        bhi = (x + sx, y + sy, lo[2] + sz)
        if keep_out_xy is not None:
            kx, ky = keep_out_xy
            if x < kx and x + sx > -kx and y < ky and y + sy > -ky:
                continue
        if avoid_xy is not None and len(avoid_xy):
            qx = np.clip(avoid_xy[:, 0], x, x + sx)
            qy = np.clip(avoid_xy[:, 1], y, y + sy)
            if np.min(np.hypot(avoid_xy[:, 0] - qx, avoid_xy[:, 1] - qy)) < 0.8:
                continue
        clash = False
        for b in boxes:
            if x < b.hi[0] + 0.2 and x + sx > b.lo[0] - 0.2 and y < b.hi[1] + 0.2 and y + sy > b.lo[1] - 0.2:
                clash = True
                break
        if clash:
            continue
        boxes.append(Box(tuple(map(float, blo)), tuple(map(float, bhi))))
    return tuple(boxes)
