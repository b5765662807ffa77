"""The world: the generated firefighter training area (paper Fig. 19) and worlds from files."""
import math

import cv2
import numpy as np
import pytest

from bridge.world import World, WorldError
from bridge.worldgen import (AREA_SIZE_M, AREA_SW_NED, TAKEOFF_NED, TALLEST_M, corner_count, firefighter_area,
                             load_world, load_world_folder, nadir_view, save_world)

# A 752 x 480 camera with a 100 deg horizontal field of view, looking straight down.
CAM_W, CAM_H, HFOV = 752, 480, 100.0


@pytest.fixture(scope="module")
def world():
    return firefighter_area(seed=1)          # its build time is tools.bench.render's to print


# --- generation -------------------------------------------------------------------------

def test_same_seed_same_world_other_seed_other_world(world):
    again = firefighter_area(seed=1, cache=False)          # made again, not read from the world cache
    assert np.array_equal(again.height_m, world.height_m)
    assert np.array_equal(again.texture, world.texture)
    assert (again.m_per_px, again.north0_m, again.east0_m) == (world.m_per_px, world.north0_m, world.east0_m)
    # another seed (on a coarser grid, to keep the test quick) changes texture and clutter
    a, b = firefighter_area(seed=1, m_per_px=0.05, cache=False), firefighter_area(seed=2, m_per_px=0.05, cache=False)
    assert a.shape == b.shape
    assert np.mean(a.texture != b.texture) > 0.9
    assert not np.array_equal(a.height_m, b.height_m)
    # ... but not the plan: the tower stands where it stands
    assert a.height_m.max() == pytest.approx(TALLEST_M, abs=0.01) == b.height_m.max()


def test_extent_covers_the_area_and_its_margin(world):
    assert world.m_per_px == 0.02
    assert world.height_m.dtype == np.float32 and world.texture.dtype == np.uint8
    size_n, size_e = world.size_m
    assert size_n >= AREA_SIZE_M[0] + 2 * 10.0 - 1e-9 and size_e >= AREA_SIZE_M[1] + 2 * 10.0 - 1e-9
    # the area (NED north -3..39, east -3..29) lies 10 m inside every edge
    assert world.north0_m <= AREA_SW_NED[0] - 10.0 + 1e-9 and world.east0_m <= AREA_SW_NED[1] - 10.0 + 1e-9
    assert world.north0_m + size_n >= AREA_SW_NED[0] + AREA_SIZE_M[0] + 10.0 - 1e-9
    assert world.east0_m + size_e >= AREA_SW_NED[1] + AREA_SIZE_M[1] + 10.0 - 1e-9
    small = firefighter_area(seed=1, m_per_px=0.05, margin_m=2.0)
    assert small.size_m == pytest.approx((46.0, 36.0))


def test_tallest_structure_is_8_3_m_and_inside_the_area(world):
    h = world.height_m
    assert h.max() == pytest.approx(TALLEST_M, abs=0.01)
    r, c = np.unravel_index(np.argmax(h), h.shape)
    n, e = world.north0_m + r * world.m_per_px, world.east0_m + c * world.m_per_px
    assert AREA_SW_NED[0] <= n <= AREA_SW_NED[0] + AREA_SIZE_M[0]
    assert AREA_SW_NED[1] <= e <= AREA_SW_NED[1] + AREA_SIZE_M[1]
    assert h.min() >= 0.0                         # nothing below the datum
    # several structure heights: the tower, the house ridge, the hall, containers, walls
    levels = np.unique(np.round(h[h > 1.9], 1))
    for expected in (8.3, 8.0, 6.5, 5.4, 5.18, 4.45, 4.2, 2.59, 2.5, 2.0):
        assert np.any(np.abs(levels - expected) < 0.06), expected
    # open ground undulates by a few centimetres
    ground = h[(h < 0.1)]
    assert 0.02 < np.percentile(ground, 99) < 0.1


def test_takeoff_pads_are_flat_at_the_datum(world):
    for n, e in TAKEOFF_NED:
        assert world.height_at(n, e) == 0.0
        nn, ee = np.meshgrid(np.linspace(n - 1.0, n + 1.0, 21), np.linspace(e - 1.0, e + 1.0, 21))
        assert np.all(world.height_at(nn, ee) == 0.0)


def test_walls_are_sharp_steps(world):
    """A wall is a step between neighbouring cells, not a ramp."""
    h = world.height_m
    # the maze wall at area east 9 (NED east 6), area north 10..18: sample across it at NED north 10
    r = int(round((10.0 - world.north0_m) / world.m_per_px))
    row = h[r, int(round((5.0 - world.east0_m) / world.m_per_px)):int(round((7.0 - world.east0_m) / world.m_per_px))]
    top = row > 2.4
    assert 10 <= top.sum() <= 14                      # 0.24 m at 2 cm
    assert np.all((row > 2.4) | (row < 0.1))          # nothing in between


def test_height_at_is_the_grid_at_cell_centres_and_bilinear_between(world):
    rng = np.random.default_rng(0)
    rows, cols = world.shape
    m = world.m_per_px
    r = rng.integers(0, rows - 1, 2000)
    c = rng.integers(0, cols - 1, 2000)
    n, e = world.north0_m + r * m, world.east0_m + c * m
    np.testing.assert_allclose(world.height_at(n, e), world.height_m[r, c], atol=1e-5)
    # between centres: bilinear in the four neighbours
    fr, fc = rng.uniform(0, 1, 2000), rng.uniform(0, 1, 2000)
    h = world.height_m.astype(float)
    expect = ((1 - fr) * (1 - fc) * h[r, c] + (1 - fr) * fc * h[r, c + 1]
              + fr * (1 - fc) * h[r + 1, c] + fr * fc * h[r + 1, c + 1])
    np.testing.assert_allclose(world.height_at(n + fr * m, e + fc * m), expect, atol=1e-4)
    # on the tower roof and outside the grid
    assert world.height_at(*_area(38.5, 22.0)) == pytest.approx(8.0, abs=1e-5)
    assert world.height_at(world.north0_m - 1.0, 0.0) == 0.0
    assert isinstance(world.height_at(0.0, 0.0), float)


def _area(a_north, a_east):
    return a_north + AREA_SW_NED[0], a_east + AREA_SW_NED[1]


def _second_peak(img: np.ndarray, r: int, c: int, p: int) -> float:
    """Highest normalised cross-correlation of the patch at (r, c) anywhere but near itself."""
    tpl = img[r:r + p, c:c + p]
    res = cv2.matchTemplate(img, tpl, cv2.TM_CCOEFF_NORMED)
    assert res[r, c] == pytest.approx(1.0, abs=1e-3)
    res[max(0, r - p):r + p, max(0, c - p):c + p] = -1.0
    return float(res.max())


def _scales(tex: np.ndarray):
    """The texture at the grid's 2 cm, 8 cm and 32 cm per pixel, and its detail (minus a
    3 px Gaussian blur) at each scale."""
    for f, p in ((1, 32), (4, 32), (16, 24)):
        img = tex if f == 1 else cv2.resize(tex, (tex.shape[1] // f, tex.shape[0] // f), interpolation=cv2.INTER_AREA)
        yield f, p, img, img - cv2.GaussianBlur(img, (0, 0), 3.0)


def _autocorrelation_peak(img: np.ndarray, exclude: int) -> float:
    """Largest normalised autocorrelation at shifts beyond `exclude` px (up to half the image)."""
    x = img.astype(np.float64) - img.mean()
    rows, cols = x.shape
    shape = (2 * rows, 2 * cols)
    f = np.fft.rfft2(x, s=shape)
    ac = np.fft.irfft2(f * np.conj(f), s=shape)
    one = np.fft.rfft2(np.ones_like(x), s=shape)
    overlap = np.fft.irfft2(one * np.conj(one), s=shape)
    ac = np.fft.fftshift(ac / np.maximum(overlap, 1.0) / x.var())
    ac = ac[rows - rows // 2:rows + rows // 2, cols - cols // 2:cols + cols // 2]
    cr, cc = rows // 2, cols // 2
    ac[cr - exclude:cr + exclude + 1, cc - exclude:cc + exclude + 1] = 0.0
    return float(ac.max())


def _texture_has_no_period(tex: np.ndarray) -> float:
    worst = 0.0
    for f, _, _, detail in _scales(tex):
        if f == 1:                                      # a 20 m square of the grid itself
            r, c = detail.shape[0] // 2, detail.shape[1] // 2
            detail = detail[r - 512:r + 512, c - 512:c + 512]
        worst = max(worst, _autocorrelation_peak(detail, exclude=6))
    return worst


def test_texture_has_no_period(world):
    """No tiles: the texture's detail, shifted by anything more than a few pixels, does not
    correlate with itself, at 2, 8 and 32 cm per pixel."""
    assert _texture_has_no_period(world.texture.astype(np.float32)) < 0.3


def test_patches_a_tracker_would_pick_are_unique(world):
    """A patch around a Shi-Tomasi corner correlates with nothing but itself (normalised
    cross-correlation, second peak < 0.8), at 2, 8 and 32 cm per pixel; plus random patches
    of the raw orthophoto at the grid's scale. The corner patches are compared as detail
    (minus a blur): a roof edge or a shadow border correlates with itself shifted along
    the edge, which is not a repetition."""
    rng = np.random.default_rng(7)
    tex = world.texture.astype(np.float32)
    for r, c in zip(rng.integers(0, tex.shape[0] - 48, 3), rng.integers(0, tex.shape[1] - 48, 3)):
        assert _second_peak(tex, int(r), int(c), 48) < 0.8
    for f, p, img, detail in _scales(tex):
        pts = cv2.goodFeaturesToTrack(np.clip(img, 0, 255).astype(np.uint8), 2000, 0.01, 10, blockSize=7)
        pts = pts.reshape(-1, 2).astype(int)
        ok = (pts[:, 0] >= p) & (pts[:, 1] >= p) & (pts[:, 0] < img.shape[1] - p) & (pts[:, 1] < img.shape[0] - p)
        for x, y in pts[ok][rng.choice(int(ok.sum()), 10 if f == 1 else 25, replace=False)]:
            assert _second_peak(detail, y - p // 2, x - p // 2, p) < 0.8, (f, x, y)


def test_the_repetition_checks_catch_a_tiled_texture(world):
    """Sanity check of the two tests above: the same texture, cut to a tile and tiled, fails."""
    tile = world.texture[1000:1400, 1000:1300].astype(np.float32)
    tiled = np.tile(tile, (8, 9))[:world.shape[0], :world.shape[1]]
    assert _second_peak(tiled, 50, 60, 48) > 0.99
    assert _texture_has_no_period(tiled) > 0.9


@pytest.mark.parametrize("name, north, east", [
    ("take-off pad", 0.0, 0.0), ("concrete apron", 3.0, 9.5), ("asphalt", 12.0, 13.0),
    ("gravel strip", -3.8, 12.0), ("grass margin", -10.0, 20.0), ("rubble field", 19.0, 4.5),
    ("hall roof", 12.5, 22.5)])
def test_corners_to_track_from_1_m(world, name, north, east):
    img = nadir_view(world, north, east, 1.0, HFOV, CAM_W, CAM_H)
    assert img.shape == (CAM_H, CAM_W)
    # 1 m up, the camera sees 2.4 m x 1.5 m: 3.2 mm per image pixel from the 2 cm grid
    assert 2 * math.tan(math.radians(HFOV / 2)) / CAM_W == pytest.approx(0.00317, abs=1e-4)
    n = corner_count(img)
    assert n >= 100, f"{name}: {n} corners"
    _spread(img)


@pytest.mark.parametrize("north, east", [(18.0, 13.0), (5.0, 13.0), (31.0, 13.0)])
def test_corners_to_track_from_20_m(world, north, east):
    img = nadir_view(world, north, east, 20.0, HFOV, CAM_W, CAM_H)
    n = corner_count(img)
    assert n >= 100, f"{n} corners"
    _spread(img)


def _spread(img):
    """Corners over the whole image, not bunched on one feature: in 14 of 16 cells of a 4x4 grid."""
    pts = cv2.goodFeaturesToTrack(img, 1000, 0.01, 10, blockSize=7).reshape(-1, 2)
    cells = {(int(x * 4 // img.shape[1]), int(y * 4 // img.shape[0])) for x, y in pts}
    assert len(cells) >= 14


def test_texture_has_exposure_headroom(world):
    t = world.texture
    assert t.min() > 0 and t.max() < 255
    assert 80 < t.mean() < 170 and t.std() > 20


def test_nadir_view_refuses_to_leave_the_world(world):
    with pytest.raises(WorldError, match="leaves the world"):
        nadir_view(world, 0.0, 0.0, 20.0)          # 48 m wide: the take-off point is 10 m from the edge


def test_generation_arguments_are_checked():
    for kw, msg in (({"m_per_px": 0.0}, "m_per_px = 0.0 must be positive"),
                    ({"m_per_px": 0.5}, "too coarse"), ({"margin_m": -1.0}, "margin_m = -1.0")):
        with pytest.raises(WorldError, match=msg):
            firefighter_area(**kw)


def test_one_point_is_the_array_code_to_the_bit(world):
    """height_at of one point (Python floats: the bridge asks at every exchange) against the same
    points through the array code: inside, on the last row and column, outside, not finite."""
    rng = np.random.default_rng(4)
    rows, cols = world.shape
    n0, e0, m = world.north0_m, world.east0_m, world.m_per_px
    pts = [(n0 + rng.uniform(-1.0, rows * m + 1.0), e0 + rng.uniform(-1.0, cols * m + 1.0)) for _ in range(20000)]
    pts += [(n0 + (rows - 1) * m, e0 + rng.integers(cols) * m) for _ in range(500)]
    pts += [(n0 + rng.integers(rows) * m, e0 + (cols - 1) * m) for _ in range(500)]
    pts += [(x, e0 + 3.0) for x in (math.nan, math.inf, -math.inf, n0, n0 - 1e-12, n0 + (rows - 1) * m + 1e-9)]
    with np.errstate(invalid="ignore"):
        for a, b in pts:
            ref = world.height_at(np.array([a]), np.array([b]))[0]
            for x, y in ((a, b), (np.float64(a), np.float64(b))):
                got = world.height_at(x, y)
                assert type(got) is float and got == ref, (a, b)
    assert world.height_at(2.0, 3) == world.height_at(np.array([2.0]), np.array([3.0]))[0]


# --- the world cache ----------------------------------------------------------------------

def test_the_cache_gives_the_world_it_would_make_and_mends_a_bad_file(tmp_path, monkeypatch, caplog):
    import logging
    from bridge import worldgen
    monkeypatch.setenv(worldgen.WORLD_CACHE_ENV, str(tmp_path / "cache"))
    made = firefighter_area(seed=3, m_per_px=0.05, cache=False)
    first = firefighter_area(seed=3, m_per_px=0.05)                 # made and kept
    files = list((tmp_path / "cache").iterdir())
    assert [f.suffix for f in files] == [".npz"]                      # one file, no part left behind
    again = firefighter_area(seed=3, m_per_px=0.05)                 # read back
    for w in (first, again):
        assert np.array_equal(w.height_m, made.height_m) and np.array_equal(w.texture, made.texture)
        assert (w.m_per_px, w.north0_m, w.east0_m) == (made.m_per_px, made.north0_m, made.east0_m)
        assert w.height_m.dtype == np.float32 and w.texture.dtype == np.uint8 and w.height_m.flags.writeable
    again.height_m[:] = 99.0                                        # a caller's copy: the cache is not touched
    assert np.array_equal(firefighter_area(seed=3, m_per_px=0.05).height_m, made.height_m)
    # other arguments, other files; the margin is part of the key
    firefighter_area(seed=3, m_per_px=0.05, margin_m=2.0)
    assert len(list((tmp_path / "cache").iterdir())) == 2
    # a file cut short (a killed writer's) or overwritten: made again, said in one line, replaced
    data = files[0].read_bytes()
    for bad in (data[: len(data) // 3], b"garbage"):
        files[0].write_bytes(bad)
        caplog.clear()
        with caplog.at_level(logging.INFO, logger="bridge.worldgen"):
            w = firefighter_area(seed=3, m_per_px=0.05)
        assert np.array_equal(w.texture, made.texture)
        lines = [r.getMessage() for r in caplog.records]
        assert len(lines) == 1 and "unreadable" in lines[0] and "making the world again" in lines[0], lines
        assert files[0].read_bytes() == data
    # off, or a folder it cannot write: the world all the same
    monkeypatch.setenv(worldgen.WORLD_CACHE_ENV, "off")
    assert worldgen.world_cache_dir() is None
    assert np.array_equal(firefighter_area(seed=3, m_per_px=0.05).texture, made.texture)
    (tmp_path / "file").write_text("not a folder")
    monkeypatch.setenv(worldgen.WORLD_CACHE_ENV, str(tmp_path / "file" / "cache"))
    assert np.array_equal(firefighter_area(seed=3, m_per_px=0.05).texture, made.texture)


def test_the_cache_key_changes_with_the_generator(tmp_path, monkeypatch):
    from bridge import worldgen
    monkeypatch.setenv(worldgen.WORLD_CACHE_ENV, str(tmp_path))
    a = worldgen._cache_path(1, 0.02, 10.0)
    assert a == worldgen._cache_path(np.int64(1), 0.02, 10.0) and a.parent == tmp_path
    assert len({a, worldgen._cache_path(2, 0.02, 10.0), worldgen._cache_path(1, 0.05, 10.0),
                worldgen._cache_path(1, 0.02, 2.0)}) == 4
    monkeypatch.setattr(worldgen, "_source_digest", "another generator")
    assert worldgen._cache_path(1, 0.02, 10.0) != a
    assert worldgen._cache_path([1, 2], 0.02, 10.0) is None          # a seed sequence: made, not kept


# --- files ------------------------------------------------------------------------------

def test_save_and_load_round_trip(world, tmp_path):
    img, hgt = save_world(world, tmp_path / "w")
    assert img == tmp_path / "w" / "texture.png" and hgt == tmp_path / "w" / "height.npy"
    assert (tmp_path / "w" / "world.toml").is_file()
    back = load_world_folder(tmp_path / "w")
    assert np.array_equal(back.texture, world.texture)
    assert np.array_equal(back.height_m, world.height_m)
    assert (back.m_per_px, back.north0_m, back.east0_m) == (world.m_per_px, world.north0_m, world.east0_m)
    assert back.height_at(*_area(38.5, 22.0)) == world.height_at(*_area(38.5, 22.0))
    # the files are drawn north up: the first row of the PNG is the world's last (northern) row
    png = cv2.imread(str(img), cv2.IMREAD_UNCHANGED)
    assert png.dtype == np.uint8 and png.ndim == 2
    assert np.array_equal(png[0], world.texture[-1])
    assert np.array_equal(np.load(hgt)[0], world.height_m[-1])


def _pair(tmp_path, w=120, h=80, texture=None, height=None):
    tex = texture if texture is not None else np.random.default_rng(0).integers(20, 230, (h, w), dtype=np.uint8)
    hgt = height if height is not None else np.zeros((h, w), np.float32)
    tp, hp = tmp_path / "t.png", tmp_path / "h.npy"
    cv2.imwrite(str(tp), tex)
    np.save(hp, hgt)
    return tp, hp


def test_load_world_is_north_up_with_the_origin_at_the_south_west_pixel(tmp_path):
    tex = np.full((80, 120), 100, np.uint8)
    tex[0, :] = 200                                    # first image row: the north edge
    hgt = np.zeros((80, 120), np.float32)
    hgt[0, 0] = 5.0                                    # north-west corner
    tp, hp = _pair(tmp_path, texture=tex, height=hgt)
    w = load_world(tp, hp, 0.1, north0_m=-4.0, east0_m=-6.0)
    assert w.shape == (80, 120)
    assert np.all(w.texture[-1] == 200) and np.all(w.texture[0] == 100)
    assert w.height_at(-4.0 + 79 * 0.1, -6.0) == pytest.approx(5.0)     # north-west corner
    assert w.height_at(-4.0, -6.0) == 0.0
    assert w.size_m == pytest.approx((7.9, 11.9))


def test_load_world_converts_colour_and_16_bit(tmp_path):
    rng = np.random.default_rng(1)
    colour = rng.integers(0, 256, (40, 50, 3), dtype=np.uint8)
    cv2.imwrite(str(tmp_path / "c.png"), colour)
    deep = (rng.integers(0, 65536, (40, 50))).astype(np.uint16)
    cv2.imwrite(str(tmp_path / "d.png"), deep)
    hmap = rng.integers(0, 1000, (40, 50)).astype(np.uint16)          # centimetres
    cv2.imwrite(str(tmp_path / "h16.png"), hmap)
    cv2.imwrite(str(tmp_path / "h8.png"), (hmap // 10).astype(np.uint8))
    w = load_world(tmp_path / "c.png", tmp_path / "h16.png", 0.05, height_scale_m=0.01)
    assert w.texture.dtype == np.uint8
    assert np.array_equal(w.texture, cv2.cvtColor(colour, cv2.COLOR_BGR2GRAY)[::-1])
    np.testing.assert_allclose(w.height_m, hmap[::-1] * 0.01, atol=1e-5)
    w = load_world(tmp_path / "d.png", tmp_path / "h8.png", 0.05, height_scale_m=0.1)
    assert np.array_equal(w.texture, np.rint(deep / 257.0).astype(np.uint8)[::-1])
    np.testing.assert_allclose(w.height_m, (hmap // 10)[::-1] * 0.1, atol=1e-5)


def test_load_world_errors(tmp_path):
    tp, hp = _pair(tmp_path)
    with pytest.raises(WorldError, match=r"^world texture .*nope\.png not found$"):
        load_world(tmp_path / "nope.png", hp, 0.1)
    with pytest.raises(WorldError, match=r"^world height map .*nope\.npy not found$"):
        load_world(tp, tmp_path / "nope.npy", 0.1)
    (tmp_path / "bad.png").write_bytes(b"\x89PNG\r\n\x1a\n this is not a png")
    with pytest.raises(WorldError, match=r"world texture .*bad\.png: not a readable image"):
        load_world(tmp_path / "bad.png", hp, 0.1)
    with pytest.raises(WorldError, match=r"world height map .*bad\.png: not a readable image"):
        load_world(tp, tmp_path / "bad.png", 0.1)
    (tmp_path / "bad.npy").write_bytes(b"not numpy")
    with pytest.raises(WorldError, match=r"world height map .*bad\.npy: not a readable \.npy file"):
        load_world(tp, tmp_path / "bad.npy", 0.1)
    np.save(tmp_path / "cube.npy", np.zeros((80, 120, 2)))
    with pytest.raises(WorldError, match=r"shape \(80, 120, 2\)"):
        load_world(tp, tmp_path / "cube.npy", 0.1)
    cv2.imwrite(str(tmp_path / "hcol.png"), np.zeros((80, 120, 3), np.uint8))
    with pytest.raises(WorldError, match="3 channels"):
        load_world(tp, tmp_path / "hcol.png", 0.1)
    np.save(tmp_path / "small.npy", np.zeros((80, 100), np.float32))
    with pytest.raises(WorldError, match=r"^height map 100x80 px \(.*small\.npy\) and texture 120x80 px "
                                         r"\(.*t\.png\) differ in size$"):
        load_world(tp, tmp_path / "small.npy", 0.1)
    for bad in (0.0, -0.02, float("nan"), float("inf")):
        with pytest.raises(WorldError, match="m_per_px = .* must be a positive number"):
            load_world(tp, hp, bad)
    with pytest.raises(WorldError, match="height_scale_m = 0.0 must be a positive number"):
        load_world(tp, hp, 0.1, height_scale_m=0.0)
    with pytest.raises(WorldError, match="north0_m = nan must be a finite number"):
        load_world(tp, hp, 0.1, north0_m=float("nan"))
    nan = np.zeros((80, 120), np.float32)
    nan[3, 4] = np.nan
    nan[5, 6] = np.inf
    np.save(tmp_path / "nan.npy", nan)
    with pytest.raises(WorldError, match=r"world height map .*nan\.npy: 2 NaN or infinite values"):
        load_world(tp, tmp_path / "nan.npy", 0.1)


def test_error_messages_are_one_line(tmp_path):
    tp, hp = _pair(tmp_path)
    np.save(tmp_path / "small.npy", np.zeros((80, 100), np.float32))
    for call in (lambda: load_world(tmp_path / "x.png", hp, 0.1), lambda: load_world(tp, tmp_path / "small.npy", 0.1),
                 lambda: load_world_folder(tmp_path / "none")):
        with pytest.raises(WorldError) as exc:
            call()
        assert "\n" not in str(exc.value)


def test_load_world_folder_errors(world, tmp_path):
    with pytest.raises(WorldError, match=r"^world folder .*none not found$"):
        load_world_folder(tmp_path / "none")
    (tmp_path / "empty").mkdir()
    with pytest.raises(WorldError, match=r"^world folder .*empty has no world\.toml$"):
        load_world_folder(tmp_path / "empty")

    folder = tmp_path / "w"
    folder.mkdir()
    _pair(folder)
    (folder / "world.toml").write_text('texture = "t.png"\nheight = "h.npy"\nm_per_px = 0.1\nnorth0_m = 1.0\n')
    w = load_world_folder(folder)
    assert w.shape == (80, 120) and w.north0_m == 1.0 and w.east0_m == 0.0

    # a world.toml naming a texture that is not there
    (folder / "world.toml").write_text('texture = "missing.png"\nheight = "h.npy"\nm_per_px = 0.1\n')
    with pytest.raises(WorldError, match=r"^world texture .*missing\.png not found$"):
        load_world_folder(folder)
    # the default names, with the texture deleted
    save_world(World(np.zeros((4, 5), np.float32), np.zeros((4, 5), np.uint8), 0.5), tmp_path / "s")
    (tmp_path / "s" / "texture.png").unlink()
    with pytest.raises(WorldError, match=r"^world texture .*texture\.png not found$"):
        load_world_folder(tmp_path / "s")

    for text, msg in (('m_per_px = 0.1\ncolour = "grey"\n', r"unknown key 'colour' \(known: format, texture"),
                      ('texture = "t.png"\n', "m_per_px missing"),
                      ('m_per_px = 0.1\nformat = 2\n', "format = 2"),
                      ('m_per_px = "fine"\n', "m_per_px = 'fine' must be a positive number"),
                      ('m_per_px = 0.1\ntexture = 3\n', "texture = 3 must be a file name"),
                      ('m_per_px = = 0.1\n', r"world file .*world\.toml: ")):
        (folder / "world.toml").write_text(text)
        with pytest.raises(WorldError, match=msg):
            load_world_folder(folder)


def test_flying_into_a_structure_is_reported_once(caplog):
    """The world's surface above the landing gear (a flight into a wall or roof): one clear
    log line and a count, not a silent catapult by the ground springs."""
    import numpy as np
    from bridge.world import World
    from common.config import Scenario
    from tools.sim import Simulation
    tex = np.full((401, 401), 120, np.uint8)
    sim = Simulation(Scenario(duration_s=1.0), gcs_url=None, speed=0)
    v = sim.vehicles[0]
    v.bridge.world = World(np.zeros((401, 401), np.float32), tex, 0.02, -4.0, -4.0)
    sim.run(0.5)
    assert v.bridge.collisions == 0                           # standing on the pad is no collision
    v.bridge.world = World(np.full((401, 401), 2.0, np.float32), tex, 0.02, -4.0, -4.0)   # a 2 m block appears
    sim.run(1.0)
    assert v.bridge.collisions == 1
    assert sum("flew into the world" in r.getMessage() for r in caplog.records) == 1
    assert sim.summary()["vehicles"][0]["collisions"] == 1
