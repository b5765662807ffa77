"""A triangulated mesh of a height map (paper: "the terrain map is triangulated to create a
dense mesh").

One vertex per observed cell, at the cell's centre and surface: (north, east, down) in the
map frame (NED, down = datum_down_m - height). Every quad of four observed neighbouring
cells, (i, j), (i, j+1), (i+1, j), (i+1, j+1), gives two triangles split along the diagonal
(i, j) - (i+1, j+1); a quad with an unobserved corner gives none, so holes in the map stay
holes. Where neighbouring heights jump (a roof edge) the triangles across the jump stand
steep, as they come: the mesh is the height field's, not a reconstruction of walls.

Faces wind counter-clockwise seen from above (from -down), so their normals point up:
n = (b - a) x (c - a) has a negative down component. Triangle "A" of quad (i, j) is
(i, j), (i, j+1), (i+1, j+1) (the half where the east offset inside the quad is at least
the north offset), triangle "B" is (i, j), (i+1, j+1), (i+1, j); face 2 q is the A of quad q and
2 q + 1 its B, quads numbered in row-major order of the quads that exist.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from groundstation.mapping.heightmap import HeightMap

__all__ = ["HeightMesh", "heightmap_mesh"]


@dataclass(frozen=True)
class HeightMesh:
    vertices_m: np.ndarray         # (V, 3) float64, map frame NED
    faces: np.ndarray              # (F, 3) int64 vertex indices, counter-clockwise from above
    vertex_cell: np.ndarray        # (V, 2) int64, the (i, j) height-map cell of each vertex
    face_quad: np.ndarray          # (F, 2) int64, the (i, j) of the quad's south-west cell
    vertex_index: np.ndarray       # (rows, cols) int64, the vertex of each cell, -1 unobserved

    @property
    def face_normals(self) -> np.ndarray:
        """Unit normals (F, 3), pointing up (negative down component) for a height field."""
        v = self.vertices_m
        a, b, c = v[self.faces[:, 0]], v[self.faces[:, 1]], v[self.faces[:, 2]]
        n = np.cross(b - a, c - a)
        return n / np.linalg.norm(n, axis=1, keepdims=True)

    @property
    def face_centres(self) -> np.ndarray:
        return self.vertices_m[self.faces].mean(axis=1)


def heightmap_mesh(hm: HeightMap) -> HeightMesh:
    """The mesh of a height map: a vertex per observed cell, two triangles per quad of observed cells."""
    h = hm.height_m
    obs = np.isfinite(h)
    index = np.full(h.shape, -1, np.int64)
    ii, jj = np.nonzero(obs)
    index[ii, jj] = np.arange(len(ii))
    north = hm.north0_m + hm.cell_m * ii
    east = hm.east0_m + hm.cell_m * jj
    down = hm.datum_down_m - h[ii, jj].astype(np.float64)
    vertices = np.stack([north, east, down], axis=1)
    quad = obs[:-1, :-1] & obs[:-1, 1:] & obs[1:, :-1] & obs[1:, 1:]
    qi, qj = np.nonzero(quad)
    v00, v01 = index[qi, qj], index[qi, qj + 1]
    v10, v11 = index[qi + 1, qj], index[qi + 1, qj + 1]
    faces = np.empty((2 * len(qi), 3), np.int64)
    faces[0::2] = np.stack([v00, v01, v11], axis=1)         # A: east of the diagonal
    faces[1::2] = np.stack([v00, v11, v10], axis=1)         # B: north of the diagonal
    face_quad = np.repeat(np.stack([qi, qj], axis=1), 2, axis=0).astype(np.int64)
    return HeightMesh(vertices_m=vertices, faces=faces, vertex_cell=np.stack([ii, jj], axis=1).astype(np.int64),
                      face_quad=face_quad, vertex_index=index)
