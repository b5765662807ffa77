"""The ground station's mapper (paper, "3-D Mapping"): the sparse part (keyframes, pose graph,
bundle adjustment) and the dense part, one module per stage:

- `stereo`: per stereo frame, rectification, SGBM disparity, 3-D points with grey values;
- `occupancy`: a bounded 3-D log-odds occupancy grid in the map frame fed with those points;
- `heightmap`: the terrain (height up per north/east cell) thresholded out of the grid, and
  its files (heightmap.npy + heightmap.json, a PNG for a person);
- `mesh`: two triangles per quad of observed height-map cells;
- `texture`: per face the image with the smallest incidence angle among those that see it
  whole, as an orthographic texture atlas; OBJ + MTL + PNG; the grey value per cell.

The dense stages are pure (numpy, OpenCV, numba; no command line) and each is tested on its
own (tests/test_dense.py). Frames: the map frame is NED, metres; camera frames are OpenCV's;
poses are 4 x 4 float64 T_a_b (maps b coordinates into a).
"""
from common.errors import SflyError


class MappingError(SflyError):
    """A mapping stage given input it cannot use (a calibration, a grid, a map file)."""
