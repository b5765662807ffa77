"""A texture per face of the height-map mesh, from the image that sees it most frontally
(paper: "projecting all triangular faces in the mesh onto the images, from which the faces
are entirely visible, and texturing each face with the image that has the smallest
incident angle relative to the face normal").

A view (`View`: an image, its camera as a companion.euroc.CameraInfo, and T_map_cam, the
camera's pose in the map frame) sees a face whole when each of its three vertices
- is in front of the camera (z > `min_depth_m`) and within the lens's calibrated field
  (its undistorted normalised radius no larger than that of the image corners: beyond it
  the radial-tangential polynomial folds back and would put far points inside the image),
- projects inside the image (pixel centres 0..W-1, 0..H-1, through the distortion), and
- is not occluded: walking from the vertex towards the optical centre over the height map
  (the mesh's own surface, interpolated on its triangles) in horizontal steps of half a
  cell, no surface rises more than `occlusion_tol_m` above the ray before the ray climbs
  above the highest surface (blocks of 8 x 8 cells whose highest point the rising ray is
  already above are crossed in one step); unobserved cells occlude nothing.
Among the views that see a face whole (and see its front: the cosine of the incidence
angle, between the face normal and the ray from the face's centroid to the optical centre,
is positive) the one with the largest cosine wins; ties keep the earlier view.

The atlas. The mesh is a height field, so its texture is one orthographic texel grid over
north/east (`texels_per_cell` texels per cell side, 5 by default: 2 cm texels for 10 cm
cells), each quad owning its k x k texels and each texel belonging to the quad's triangle
that holds its centre: a texel is the colour, sampled bilinearly in the face's chosen image,
of the point of that triangle above it. The texture coordinates of a vertex are its
north/east position in the grid, so the atlas is also an orthophoto of the map (north up in
the PNG). Steep faces across a height jump are thin in this grid, so their texture is
stretched from a strip one or two texels wide: the price of an atlas without packing.

Streaming: `TextureBuilder.add(view)` chooses and samples with one view at a time (a face
that a later view sees more frontally is re-sampled from it), so the images need not all be
in memory; `texture_mesh` runs it over an iterable. Out: `TexturedMesh` (per face the
chosen view and its cosine, the atlas, the texture coordinates, the grey value per height-map
cell) and `write_obj` (OBJ + MTL + PNG through trimesh's exporter).
"""
from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from numba import njit

from companion.euroc import CameraInfo
from groundstation.mapping import MappingError
from groundstation.mapping.heightmap import HeightMap
from groundstation.mapping.mesh import HeightMesh

__all__ = ["View", "TextureConfig", "TextureBuilder", "TexturedMesh", "texture_mesh", "write_obj"]


class TextureError(MappingError):
    """A view or a mesh that cannot be textured, or a texture that cannot be written."""


@dataclass(frozen=True)
class View:
    image: np.ndarray                  # (H, W) uint8 grey, or (H, W, 3) uint8 BGR as OpenCV reads
    camera: CameraInfo
    T_map_cam: np.ndarray              # 4 x 4, camera -> map


@dataclass(frozen=True)
class TextureConfig:
    texels_per_cell: int = 5
    occlusion_tol_m: float = 0.1       # a surface this much above the ray occludes
    min_depth_m: float = 0.3


@dataclass(frozen=True)
class TexturedMesh:
    mesh: HeightMesh
    face_view: np.ndarray              # (F,) int64, index of the chosen view in the order added; -1 none
    face_cos: np.ndarray               # (F,) float64, cosine of the incidence angle (0 where none)
    atlas: np.ndarray                  # (rows, cols, C) uint8, row 0 SOUTH (row index runs north)
    atlas_valid: np.ndarray            # (rows, cols) bool, texels that were sampled
    uv: np.ndarray                     # (V, 2) float64, OBJ texture coordinates (u east, v north)
    cell_grey: np.ndarray              # (hm rows, hm cols) float32 (C == 1) or (.., C), NaN untextured

    @property
    def textured_share(self) -> float:
        return float(np.mean(self.face_view >= 0)) if len(self.face_view) else 0.0


# --------------------------------------------------------------------------- kernels

@njit(cache=True, inline="always")
def _surface_down(D, n0, e0, inv, n, e):
    """The mesh surface's down at (n, e) on its triangles; NaN off the map or unobserved."""
    rows, cols = D.shape
    x = (n - n0) * inv
    y = (e - e0) * inv
    i = int(math.floor(x))
    j = int(math.floor(y))
    if i < 0 or j < 0 or i >= rows - 1 or j >= cols - 1:
        return np.nan
    fx = x - i
    fy = y - j
    h00 = D[i, j]
    h11 = D[i + 1, j + 1]
    if fy >= fx:
        h01 = D[i, j + 1]
        return h00 + fy * (h01 - h00) + fx * (h11 - h01)
    h10 = D[i + 1, j]
    return h00 + fx * (h10 - h00) + fy * (h11 - h10)


@njit(cache=True, inline="always")
def _project(R, t, K, dist, r2max, p0, p1, p2):
    """Map point -> (u, v, z) through a radtan camera; z <= 0 or NaN u when not projectable."""
    x = R[0, 0] * p0 + R[0, 1] * p1 + R[0, 2] * p2 + t[0]
    y = R[1, 0] * p0 + R[1, 1] * p1 + R[1, 2] * p2 + t[1]
    z = R[2, 0] * p0 + R[2, 1] * p1 + R[2, 2] * p2 + t[2]
    if z <= 0.0:
        return np.nan, np.nan, z
    a = x / z
    b = y / z
    r2 = a * a + b * b
    if r2 > r2max:
        return np.nan, np.nan, z
    k1, k2, q1, q2 = dist[0], dist[1], dist[2], dist[3]
    radial = 1.0 + r2 * (k1 + k2 * r2)
    xd = a * radial + 2.0 * q1 * a * b + q2 * (r2 + 2.0 * a * a)
    yd = b * radial + q1 * (r2 + 2.0 * b * b) + 2.0 * q2 * a * b
    return K[0] * xd + K[2], K[1] * yd + K[3], z


@njit(cache=True)
def _visible_vertices(V, R, t, K, dist, r2max, W, H, C, D, BT, blk, n0, e0, cell, top_down, tol, min_z, out):
    """out[v] = the vertex projects inside the image, in front, unoccluded. BT[bi, bj] is the
    highest surface (least down) over the blk x blk cells of a block and their far edges: a
    rising ray above it crosses the block without a look at its cells."""
    inv = 1.0 / cell
    step = 0.5 * cell
    nbr, nbc = BT.shape
    for v in range(V.shape[0]):
        out[v] = False
        pn, pe, pd = V[v, 0], V[v, 1], V[v, 2]
        u, w, z = _project(R, t, K, dist, r2max, pn, pe, pd)
        if not (z > min_z) or not (u >= 0.0 and u <= W - 1.0 and w >= 0.0 and w <= H - 1.0):
            continue
        dn, de, dd = C[0] - pn, C[1] - pe, C[2] - pd
        L = math.sqrt(dn * dn + de * de)
        seen = True
        if L > 1e-9:
            rate = dd / L                                   # down change per horizontal metre (< 0: up)
            un, ue = dn / L, de / L
            s = step
            while s < L:
                rd = pd + rate * s
                if rate < 0.0 and rd < top_down:            # above every surface: nothing left to hit
                    break
                qn = pn + un * s
                qe = pe + ue * s
                x = (qn - n0) * inv
                y = (qe - e0) * inv
                bi = int(math.floor(x / blk))
                bj = int(math.floor(y / blk))
                if rate < 0.0 and 0 <= bi < nbr and 0 <= bj < nbc and BT[bi, bj] >= rd - tol:
                    # the ray only rises from here: nothing in this block reaches it; go to its exit
                    ex = ((bi + 1) * blk - x) / (un * inv) if un > 1e-12 else (
                        (bi * blk - x) / (un * inv) if un < -1e-12 else 1e30)
                    ey = ((bj + 1) * blk - y) / (ue * inv) if ue > 1e-12 else (
                        (bj * blk - y) / (ue * inv) if ue < -1e-12 else 1e30)
                    s += max(min(ex, ey), 0.0) + 1e-6
                    continue
                sd = _surface_down(D, n0, e0, inv, qn, qe)
                if sd == sd and sd < rd - tol:              # the surface is above the ray
                    seen = False
                    break
                s += step
        out[v] = seen


@njit(cache=True)
def _choose_faces(F, normals, centres, vis, C, view, best_cos, best_view, improved):
    n_imp = 0
    for f in range(F.shape[0]):
        if not (vis[F[f, 0]] and vis[F[f, 1]] and vis[F[f, 2]]):
            continue
        rx, ry, rz = C[0] - centres[f, 0], C[1] - centres[f, 1], C[2] - centres[f, 2]
        rn = math.sqrt(rx * rx + ry * ry + rz * rz)
        if rn <= 0.0:
            continue
        c = (normals[f, 0] * rx + normals[f, 1] * ry + normals[f, 2] * rz) / rn
        if c > 0.0 and c > best_cos[f]:
            best_cos[f] = c
            best_view[f] = view
            improved[n_imp] = f
            n_imp += 1
    return n_imp


@njit(cache=True)
def _sample_faces(improved, n_imp, face_quad, D, n0, e0, cell, k, R, t, K, dist, r2max, img, atlas, valid):
    """Re-sample the texels of the improved faces from this view (bilinear)."""
    H, W, nc = img.shape
    for q in range(n_imp):
        f = improved[q]
        tri_a = f % 2 == 0
        qi, qj = face_quad[f, 0], face_quad[f, 1]
        h00 = D[qi, qj]
        h01 = D[qi, qj + 1]
        h10 = D[qi + 1, qj]
        h11 = D[qi + 1, qj + 1]
        for a in range(k):
            fx = (a + 0.5) / k
            for b in range(k):
                fy = (b + 0.5) / k
                if (fy >= fx) != tri_a:
                    continue
                if tri_a:
                    d = h00 + fy * (h01 - h00) + fx * (h11 - h01)
                else:
                    d = h00 + fx * (h10 - h00) + fy * (h11 - h10)
                n = n0 + (qi + fx) * cell
                e = e0 + (qj + fy) * cell
                u, w, z = _project(R, t, K, dist, r2max, n, e, d)
                if not (u >= 0.0 and u <= W - 1.0 and w >= 0.0 and w <= H - 1.0):
                    continue
                u0 = min(int(u), W - 2)
                w0 = min(int(w), H - 2)
                du = u - u0
                dw = w - w0
                r, c = qi * k + a, qj * k + b
                for ch in range(nc):
                    atlas[r, c, ch] = ((1 - dw) * ((1 - du) * img[w0, u0, ch] + du * img[w0, u0 + 1, ch])
                                       + dw * ((1 - du) * img[w0 + 1, u0, ch] + du * img[w0 + 1, u0 + 1, ch]))
                valid[r, c] = True


# --------------------------------------------------------------------------- builder

def _camera_arrays(cam: CameraInfo, T_map_cam) -> tuple:
    if not isinstance(cam, CameraInfo):
        raise TextureError(f"texture: a view's camera must be a companion.euroc.CameraInfo, got {type(cam).__name__}")
    if cam.camera_model != "pinhole" or cam.distortion_model not in ("radial-tangential", "radtan"):
        raise TextureError(f"texture: {cam.name} is a {cam.camera_model}/{cam.distortion_model} camera; "
                           "only pinhole radial-tangential is supported")
    T = np.asarray(T_map_cam, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)) or not np.allclose(T[:3, :3].T @ T[:3, :3], np.eye(3), atol=1e-6):
        raise TextureError(f"texture: {cam.name} T_map_cam must be a finite 4 x 4 rigid transform")
    R_cam_map = T[:3, :3].T.copy()
    t_cam_map = -R_cam_map @ T[:3, 3]
    K = np.array(cam.intrinsics, dtype=np.float64)
    dist = np.zeros(4)
    dist[:min(4, len(cam.distortion))] = cam.distortion[:4]
    # the calibrated field: the undistorted radius of the image corners (and edge midpoints)
    w, h = cam.width, cam.height
    px = np.array([[-0.5, -0.5], [w - 0.5, -0.5], [-0.5, h - 0.5], [w - 0.5, h - 0.5],
                   [K[2], -0.5], [K[2], h - 0.5], [-0.5, K[3]], [w - 0.5, K[3]]], np.float64).reshape(-1, 1, 2)
    crit = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 100, 1e-12)
    und = cv2.undistortPoints(px, cam.camera_matrix(), np.array(cam.distortion, float), None, None,
                              criteria=crit).reshape(-1, 2)
    r2max = float((und ** 2).sum(axis=1).max()) * 1.0001
    return R_cam_map, t_cam_map, K, dist, r2max, T[:3, 3].copy()


class TextureBuilder:
    """Chooses each face's view and samples its texels, one view at a time."""

    def __init__(self, hm: HeightMap, mesh: HeightMesh, config: TextureConfig = TextureConfig()):
        if config.texels_per_cell < 1:
            raise TextureError(f"texture: texels_per_cell = {config.texels_per_cell} must be >= 1")
        self.hm, self.mesh, self.config = hm, mesh, config
        self._D = np.ascontiguousarray(hm.down_m(), dtype=np.float64)
        finite = self._D[np.isfinite(self._D)]
        self._top = float(finite.min()) if finite.size else 0.0
        # per 8 x 8-cell block, its highest surface (least down) including the far edges'
        # cells (the triangles of a block's last quads reach them); NaN cells occlude nothing
        b = 8
        Dn = np.where(np.isfinite(self._D), self._D, np.inf)
        rows, cols = Dn.shape
        nbr, nbc = -(-rows // b), -(-cols // b)
        pad = np.full((nbr * b + 1, nbc * b + 1), np.inf)
        pad[:rows, :cols] = Dn
        core = pad[:nbr * b, :nbc * b].reshape(nbr, b, nbc, b).min(axis=(1, 3))
        edge_r = pad[b::b, :nbc * b].reshape(nbr, nbc, b).min(axis=2)        # row (bi + 1) b
        edge_c = pad[:nbr * b, b::b].reshape(nbr, b, nbc).min(axis=1)        # col (bj + 1) b
        corner = pad[b::b, b::b]
        self._block = b
        self._BT = np.minimum(np.minimum(core, edge_r), np.minimum(edge_c, corner))
        F = len(mesh.faces)
        self._faces = np.ascontiguousarray(mesh.faces)
        self._normals = np.ascontiguousarray(mesh.face_normals) if F else np.zeros((0, 3))
        self._centres = np.ascontiguousarray(mesh.face_centres) if F else np.zeros((0, 3))
        self.face_view = np.full(F, -1, np.int64)
        self.face_cos = np.zeros(F, np.float64)
        self._improved = np.empty(F, np.int64)
        self._vis = np.zeros(len(mesh.vertices_m), np.bool_)
        k = config.texels_per_cell
        rows, cols = hm.shape
        self._k = k
        self._channels: int | None = None
        self._atlas_shape = (max(rows - 1, 1) * k, max(cols - 1, 1) * k)
        self.atlas: np.ndarray | None = None
        self.valid = np.zeros(self._atlas_shape, np.bool_)
        self.views = 0

    def add(self, view: View) -> int:
        """Consider one view; returns how many faces it now textures."""
        cam = view.camera
        img = np.asarray(view.image)
        if img.dtype != np.uint8 or img.shape[:2] != (cam.height, cam.width) or img.ndim not in (2, 3):
            raise TextureError(f"texture: {cam.name} image is {img.shape} {img.dtype}, want "
                               f"({cam.height}, {cam.width}) uint8")
        img3 = img[:, :, None] if img.ndim == 2 else img
        if self._channels is None:
            self._channels = img3.shape[2]
            self.atlas = np.zeros(self._atlas_shape + (self._channels,), np.float32)
        elif img3.shape[2] != self._channels:
            raise TextureError(f"texture: {cam.name} image has {img3.shape[2]} channels, earlier views "
                               f"{self._channels}")
        R, t, K, dist, r2max, C = _camera_arrays(cam, view.T_map_cam)
        index = self.views
        self.views += 1
        if not len(self.face_view):
            return 0
        hm, cfg = self.hm, self.config
        _visible_vertices(self.mesh.vertices_m, R, t, K, dist, r2max, cam.width, cam.height, C, self._D,
                          self._BT, self._block, hm.north0_m, hm.east0_m, hm.cell_m, self._top, cfg.occlusion_tol_m,
                          cfg.min_depth_m, self._vis)
        n_imp = _choose_faces(self._faces, self._normals, self._centres, self._vis, C, index,
                              self.face_cos, self.face_view, self._improved)
        _sample_faces(self._improved, n_imp, self.mesh.face_quad, self._D, hm.north0_m, hm.east0_m,
                      hm.cell_m, self._k, R, t, K, dist, r2max, np.ascontiguousarray(img3), self.atlas,
                      self.valid)
        return int(n_imp)

    def result(self) -> TexturedMesh:
        hm, k = self.hm, self._k
        rows, cols = hm.shape
        C = self._channels or 1
        atlas = self.atlas if self.atlas is not None else np.zeros(self._atlas_shape + (C,), np.float32)
        atlas8 = np.clip(np.rint(atlas), 0, 255).astype(np.uint8)
        vc = self.mesh.vertex_cell
        uv = np.stack([vc[:, 1] / max(cols - 1, 1), vc[:, 0] / max(rows - 1, 1)], axis=1).astype(np.float64)
        # per height-map cell: the mean of the sampled texels whose centres lie in its footprint
        a = np.arange(self._atlas_shape[0])
        b = np.arange(self._atlas_shape[1])
        ci = np.floor((a + 0.5) / k + 0.5).astype(np.int64)
        cj = np.floor((b + 0.5) / k + 0.5).astype(np.int64)
        lin = (ci[:, None] * cols + cj[None, :])[self.valid]
        cnt = np.bincount(lin, minlength=rows * cols).astype(np.float64)
        grey = np.full((rows * cols, C), np.nan, np.float64)
        has = cnt > 0
        for ch in range(C):
            s = np.bincount(lin, weights=atlas[..., ch][self.valid], minlength=rows * cols)
            grey[has, ch] = s[has] / cnt[has]
        grey = grey.reshape(rows, cols, C).astype(np.float32)
        if C == 1:
            grey = grey[..., 0]
        return TexturedMesh(mesh=self.mesh, face_view=self.face_view.copy(), face_cos=self.face_cos.copy(),
                            atlas=atlas8, atlas_valid=self.valid.copy(), uv=uv, cell_grey=grey)


def texture_mesh(hm: HeightMap, mesh: HeightMesh, views: Iterable[View],
                 config: TextureConfig = TextureConfig()) -> TexturedMesh:
    """Texture a height-map mesh from an iterable of views (the stage's one call)."""
    b = TextureBuilder(hm, mesh, config)
    for v in views:
        b.add(v)
    return b.result()


def write_obj(tm: TexturedMesh, folder: str | Path, name: str = "mesh",
              texture_name: str = "texture") -> tuple[Path, Path, Path]:
    """Write NAME.obj, NAME.mtl and TEXTURE_NAME.png (the atlas, north up) into `folder`,
    through trimesh's OBJ exporter; vertices in the map frame (NED, metres). Returns the
    three paths."""
    import PIL.Image
    import trimesh
    from trimesh.exchange.obj import export_obj
    from trimesh.visual.material import SimpleMaterial

    atlas = tm.atlas[::-1]                                 # PNG row 0 is the north edge (v = 1)
    img = PIL.Image.fromarray(atlas[..., 0] if atlas.shape[2] == 1 else atlas[..., ::-1].copy())
    mat = SimpleMaterial(image=img, name=texture_name, diffuse=(255, 255, 255, 255), ambient=(255, 255, 255, 255),
                         specular=(0, 0, 0, 255))
    m = trimesh.Trimesh(tm.mesh.vertices_m, tm.mesh.faces, process=False,
                        visual=trimesh.visual.TextureVisuals(uv=tm.uv, material=mat))
    text, files = export_obj(m, include_normals=False, include_texture=True, return_texture=True,
                             mtl_name=f"{name}.mtl", digits=4, header="sfly-hil height-map mesh, map frame NED [m]")
    out = Path(folder)
    try:
        out.mkdir(parents=True, exist_ok=True)
        obj = out / f"{name}.obj"
        obj.write_text(text)
        for fname, data in files.items():
            (out / fname).write_bytes(data)
    except OSError as e:
        raise TextureError(f"texture: cannot write {out}: {e.strerror or e}") from None
    return obj, out / f"{name}.mtl", out / f"{texture_name}.png"
