"""Tests of stigmarl.render (text and RGB rendering)."""

from __future__ import annotations

import numpy as np
import pytest

from stigmarl.render import (
    ANSI_LEGEND,
    COLORS,
    HEAT_STOPS,
    LAYER_NAMES,
    DisplayError,
    HumanWindow,
    check_display,
    colormap,
    default_cell_px,
    engine_frame,
    format_scale,
    frame_layout,
    layer_panels,
    layer_scales,
    panel_gap,
    render_ansi,
    render_frame,
    render_rgb,
    text_mask,
    text_width,
)
from stigmarl.sim.maps import FREE, HAZARD, OBSTACLE

CP = 12


def _center(r: int, c: int, cp: int = CP) -> tuple[int, int]:
    return r * cp + cp // 2, c * cp + cp // 2


def _corner(r: int, c: int, cp: int = CP) -> tuple[int, int]:
    return r * cp, c * cp


def _scene() -> dict[str, np.ndarray]:
    """A 9x10 hand-built scene; drones sit in the interior, away from other objects."""
    h, w = 9, 10
    kinds = np.zeros((h, w), dtype=np.int8)
    kinds[0, 0] = OBSTACLE
    kinds[8, 9] = HAZARD
    kinds[8, 0] = HAZARD
    victims = np.array([[0, 9], [8, 4]], dtype=np.int64)
    detected = np.array([False, True])
    covered = np.zeros((h, w), dtype=bool)
    covered[8, 0] = True  # covered hazard
    covered[8, 4] = True  # found victim's cell
    covered[4, 3] = True  # drone cell
    covered[2, 2] = True
    pos = np.array([[4, 3], [4, 7]], dtype=np.int64)
    return {
        "kinds": kinds,
        "victims": victims,
        "detected": detected,
        "covered": covered,
        "pos": pos,
    }


def _px(img: np.ndarray, yx: tuple[int, int]) -> tuple[int, int, int]:
    return tuple(int(v) for v in img[yx])


# --------------------------------------------------------------------------- shapes


def test_rgb_shape_without_fields() -> None:
    s = _scene()
    img = render_rgb(**s, cell_px=CP)
    assert img.dtype == np.uint8
    assert img.shape == (9 * CP, 10 * CP, 3)


@pytest.mark.parametrize("cp", [1, 2, 5, 12])
def test_rgb_shape_with_fields(cp: int) -> None:
    s = _scene()
    fields = np.random.default_rng(0).random((4, 9, 10))
    img = render_rgb(**s, fields=fields, cell_px=cp)
    assert img.dtype == np.uint8
    pw = 10 * cp
    assert img.shape == (9 * cp, pw + 4 * (panel_gap(cp) + pw), 3)
    # The four gaps are background colour.
    gap = panel_gap(cp)
    for k in range(4):
        x0 = pw + k * (gap + pw)
        assert (img[:, x0 : x0 + gap] == COLORS["background"]).all()


def test_layer_panels_shapes() -> None:
    panels = layer_panels(np.zeros((4, 3, 5)), cell_px=7)
    assert len(panels) == 4
    for p in panels:
        assert p.shape == (21, 35, 3)
        assert p.dtype == np.uint8


def test_bad_shapes_are_refused() -> None:
    s = _scene()
    with pytest.raises(ValueError, match="fields"):
        render_rgb(**s, fields=np.zeros((4, 3, 3)))
    with pytest.raises(ValueError, match="covered"):
        render_rgb(**{**s, "covered": np.zeros((2, 2), dtype=bool)})
    with pytest.raises(ValueError, match="comm_links"):
        render_rgb(**s, comm_links=np.ones((3, 3), dtype=bool))
    with pytest.raises(ValueError, match="outside"):
        render_ansi(**{**s, "pos": np.array([[9, 0]])})


# --------------------------------------------------------------------------- world pixels


def test_obstacle_centre_pixel() -> None:
    img = render_rgb(**_scene(), cell_px=CP)
    assert _px(img, _center(0, 0)) == COLORS["obstacle"]


def test_hazard_and_covered_hazard() -> None:
    img = render_rgb(**_scene(), cell_px=CP)
    assert _px(img, _center(8, 9)) == COLORS["hazard"]
    assert _px(img, _center(8, 0)) == COLORS["hazard_covered"]
    assert COLORS["hazard"] != COLORS["hazard_covered"]


def test_found_and_unfound_victims_differ() -> None:
    img = render_rgb(**_scene(), cell_px=CP)
    unfound = _px(img, _center(0, 9))
    found = _px(img, _center(8, 4))
    assert unfound == COLORS["victim"]
    assert found == COLORS["victim_found"]
    assert unfound != found


def test_victim_marker_keeps_coverage_visible() -> None:
    s = _scene()
    img = render_rgb(**s, cell_px=CP, sensing_radius=-1)
    # Found victim on a covered cell: its corner shows the covered tint; unfound on an uncovered.
    assert _px(img, _corner(8, 4)) == COLORS["free_covered"]
    assert _px(img, _corner(0, 9)) == COLORS["free"]


def test_drone_centre_and_corner() -> None:
    img = render_rgb(**_scene(), cell_px=CP)
    assert _px(img, _center(4, 3)) == COLORS["drone"]
    # All four corners of the drone's (covered) cell keep the cell colour.
    for dy, dx in [(0, 0), (0, CP - 1), (CP - 1, 0), (CP - 1, CP - 1)]:
        assert _px(img, (4 * CP + dy, 3 * CP + dx)) == COLORS["free_covered"]
    # Uncovered cell under the second drone.
    assert _px(img, _center(4, 7)) == COLORS["drone"]
    assert _px(img, _corner(4, 7)) == COLORS["free"]


def test_covered_and_uncovered_free_differ() -> None:
    img = render_rgb(**_scene(), cell_px=CP)
    assert _px(img, _center(2, 2)) == COLORS["free_covered"]
    assert _px(img, _center(2, 7)) == COLORS["free"]
    assert _px(img, _center(2, 2)) != _px(img, _center(2, 7))


def test_sensing_outline() -> None:
    s = _scene()
    img = render_rgb(**s, cell_px=CP, sensing_radius=1)
    # Drone 0 at (4, 3), r_s=1: window rows 3..5, cols 2..4; top edge at pixel row 3*CP.
    assert _px(img, (3 * CP, 3 * CP + 5)) == COLORS["sensing"]
    assert _px(img, (6 * CP - 1, 3 * CP + 5)) == COLORS["sensing"]
    assert _px(img, (4 * CP + 5, 2 * CP)) == COLORS["sensing"]
    assert _px(img, (4 * CP + 5, 5 * CP - 1)) == COLORS["sensing"]
    # A cell outside every window has no outline.
    assert _px(img, (0, 5 * CP)) == COLORS["free"]
    off = render_rgb(**s, cell_px=CP, sensing_radius=-1)
    assert _px(off, (3 * CP, 3 * CP + 5)) != COLORS["sensing"]


def test_sensing_outline_clipped_to_grid() -> None:
    s = _scene()
    s["pos"] = np.array([[0, 5]], dtype=np.int64)
    img = render_rgb(**s, cell_px=CP, sensing_radius=2)
    # Clipped window rows 0..2, cols 3..7: top edge on pixel row 0, bottom on 3*CP - 1.
    assert _px(img, (0, 3 * CP + 4)) == COLORS["sensing"]
    assert _px(img, (3 * CP - 1, 3 * CP + 4)) == COLORS["sensing"]
    assert _px(img, (3 * CP + 1, 3 * CP + 4)) != COLORS["sensing"]
    # Bottom-right corner drone (8, 9): window rows 6..8, cols 7..9, edges on the image border.
    s["pos"] = np.array([[8, 9]], dtype=np.int64)
    img = render_rgb(**s, cell_px=CP, sensing_radius=2)
    assert _px(img, (9 * CP - 1, 7 * CP + 4)) == COLORS["sensing"]
    assert _px(img, (6 * CP + 4, 10 * CP - 1)) == COLORS["sensing"]
    assert _px(img, (6 * CP, 7 * CP + 4)) == COLORS["sensing"]


def test_comm_link_line() -> None:
    s = _scene()
    links = np.array([[False, True], [False, False]])
    img = render_rgb(**s, cell_px=CP, sensing_radius=-1, comm_links=links)
    # Drones at (4, 3) and (4, 7): the link crosses the centre of cell (4, 5).
    assert _px(img, _center(4, 5)) == COLORS["comm_link"]
    # Drones are drawn over the link.
    assert _px(img, _center(4, 3)) == COLORS["drone"]
    none = render_rgb(**s, cell_px=CP, sensing_radius=-1)
    assert _px(none, _center(4, 5)) == COLORS["free"]


def test_comm_link_diagonal_is_connected() -> None:
    s = _scene()
    s["pos"] = np.array([[1, 1], [6, 8]], dtype=np.int64)
    links = np.array([[False, False], [True, False]])  # lower triangle is honoured too
    img = render_rgb(**s, cell_px=CP, sensing_radius=-1, comm_links=links)
    mask = (img == COLORS["comm_link"]).all(axis=2)
    x0, x1 = _center(1, 1)[1], _center(6, 8)[1]
    # One pixel per column along the major axis (x), spanning the whole segment.
    cols = np.nonzero(mask.any(axis=0))[0]
    assert mask.sum() > 0
    assert cols.min() <= x0 + CP and cols.max() >= x1 - CP
    assert np.array_equal(cols, np.arange(cols.min(), cols.max() + 1))


def test_small_cells_still_render_drones() -> None:
    s = _scene()
    for cp in (1, 2, 3):
        img = render_rgb(**s, cell_px=cp, sensing_radius=-1)
        assert _px(img, _center(4, 3, cp)) == COLORS["drone"]


# --------------------------------------------------------------------------- heat maps


def test_heat_map_single_hot_cell_is_brightest() -> None:
    h, w = 6, 7
    fields = np.zeros((4, h, w))
    fields[1, 2, 5] = 3.0
    panels = layer_panels(fields, cell_px=CP)
    lum = panels[1].astype(np.float64) @ np.array([0.299, 0.587, 0.114])
    hot_y, hot_x = _center(2, 5)
    assert lum[hot_y, hot_x] == lum.max()
    # Strictly brighter than every pixel outside the hot cell's block.
    outside = np.ones(lum.shape, dtype=bool)
    outside[2 * CP : 3 * CP, 5 * CP : 6 * CP] = False
    assert lum[hot_y, hot_x] > lum[outside].max()
    # The hot cell reaches the top of the colour scale.
    assert _px(panels[1], (hot_y, hot_x)) == tuple(int(v) for v in HEAT_STOPS[-1])


def test_heat_map_in_full_image_matches_panel() -> None:
    s = _scene()
    fields = np.zeros((4, 9, 10))
    fields[2, 3, 3] = 0.5
    img = render_rgb(**s, fields=fields, cell_px=CP)
    pw, gap = 10 * CP, panel_gap(CP)
    x0 = pw + 2 * (gap + pw)  # risk panel is the third
    y, x = _center(3, 3)
    assert _px(img, (y, x0 + x)) == tuple(int(v) for v in HEAT_STOPS[-1])
    assert _px(img, (y, x0 + x + CP)) == tuple(int(v) for v in HEAT_STOPS[0])


def test_heat_map_each_layer_own_scale() -> None:
    fields = np.zeros((4, 2, 2))
    fields[0, 0, 0] = 100.0
    fields[3, 1, 1] = 0.01
    panels = layer_panels(fields, cell_px=1)
    top = tuple(int(v) for v in HEAT_STOPS[-1])
    assert _px(panels[0], (0, 0)) == top
    assert _px(panels[3], (1, 1)) == top
    # An all-zero layer is uniformly the bottom colour (no division by zero).
    assert (panels[2] == HEAT_STOPS[0].astype(np.uint8)).all()


def test_colormap_endpoints_and_monotone_brightness() -> None:
    x = np.linspace(0.0, 1.0, 101)
    rgb = colormap(x)
    assert rgb.shape == (101, 3)
    assert tuple(rgb[0]) == tuple(HEAT_STOPS[0].astype(np.uint8))
    assert tuple(rgb[-1]) == tuple(HEAT_STOPS[-1].astype(np.uint8))
    lum = rgb.astype(np.float64) @ np.array([0.299, 0.587, 0.114])
    assert (np.diff(lum) >= -1.0).all()
    assert tuple(colormap(np.array([-5.0, np.nan]))[1]) == tuple(rgb[0])


# --------------------------------------------------------------------------- ANSI


def _tiny() -> dict[str, np.ndarray]:
    kinds = np.array(
        [
            [FREE, OBSTACLE, FREE, FREE],
            [FREE, FREE, HAZARD, FREE],
            [FREE, FREE, FREE, FREE],
        ],
        dtype=np.int8,
    )
    victims = np.array([[0, 3], [2, 0]], dtype=np.int64)
    detected = np.array([True, False])
    covered = np.zeros((3, 4), dtype=bool)
    covered[1, 0] = True
    covered[0, 3] = True  # under the found victim: victim char wins
    pos = np.array([[2, 2], [2, 2]], dtype=np.int64)
    return {
        "kinds": kinds,
        "victims": victims,
        "detected": detected,
        "covered": covered,
        "pos": pos,
    }


def test_ansi_exact_tiny_scene() -> None:
    out = render_ansi(**_tiny())
    expected = ".#.v\n,.~.\nV.*.\n" + ANSI_LEGEND
    assert out == expected


def test_ansi_single_drone_digits() -> None:
    s = _tiny()
    s["pos"] = np.array([[2, 2], [0, 0]], dtype=np.int64)
    rows = render_ansi(**s).split("\n")
    assert rows[2][2] == "0"
    assert rows[0][0] == "1"
    # Index mod 10: the 12th drone (index 11) alone on a cell shows '1'.
    kinds = np.zeros((1, 12), dtype=np.int8)
    pos = np.stack([np.zeros(12, dtype=np.int64), np.arange(12)], axis=1)
    row = render_ansi(kinds, np.zeros((0, 2)), np.zeros(0, bool), np.zeros((1, 12), bool), pos)
    assert row.split("\n")[0] == "012345678901"


def test_ansi_drone_over_victim_and_obstacle() -> None:
    s = _tiny()
    s["pos"] = np.array([[0, 3]], dtype=np.int64)
    assert render_ansi(**s).split("\n")[0] == ".#.0"


def test_ansi_rows_and_row_length() -> None:
    rng = np.random.default_rng(1)
    h, w = 7, 11
    kinds = rng.integers(0, 3, size=(h, w)).astype(np.int8)
    covered = rng.random((h, w)) < 0.5
    victims = np.array([[1, 1], [5, 9]], dtype=np.int64)
    pos = np.array([[3, 3], [3, 3], [6, 10]], dtype=np.int64)
    out = render_ansi(kinds, victims, np.array([True, False]), covered, pos)
    lines = out.split("\n")
    assert len(lines) == h + 1
    assert all(len(line) == w for line in lines[:h])
    assert lines[-1] == ANSI_LEGEND
    assert out.isascii() and "\x1b" not in out
    assert not out.endswith("\n")


# --------------------------------------------------------------------------- paper size


def test_render_rgb_paper_size_map_with_links() -> None:
    # Speed is measured by benchmarks, not here; this checks the full-size composition.
    rng = np.random.default_rng(2)
    h = w = 40
    kinds = rng.choice(np.array([0, 1, 2], dtype=np.int8), size=(h, w), p=[0.86, 0.11, 0.03])
    victims = np.stack([rng.integers(0, h, 20), rng.integers(0, w, 20)], axis=1)
    detected = rng.random(20) < 0.5
    covered = rng.random((h, w)) < 0.6
    pos = np.stack([rng.integers(0, h, 10), rng.integers(0, w, 10)], axis=1)
    fields = rng.random((4, h, w)) * 5
    links = rng.random((10, 10)) < 0.3
    links = links | links.T
    img = render_rgb(kinds, victims, detected, covered, pos, fields, comm_links=links)
    assert img.dtype == np.uint8
    assert img.shape == (h * 12, w * 12 + 4 * (panel_gap(12) + w * 12), 3)


# --------------------------------------------------------------------------- labelled frames
def _frame_scene(**kw):
    s = _scene()
    fields = np.zeros((4, 9, 10))
    fields[0, 4, 4] = 2.0
    fields[1, 8, 4] = 1.5
    return render_frame(**s, fields=fields, cell_px=CP, **kw), frame_layout((9, 10), CP)


def test_frame_shape_dtype_and_layout() -> None:
    img, lay = _frame_scene()
    assert img.dtype == np.uint8
    assert img.shape == (lay.height, lay.width, 3)
    pw = 10 * CP
    assert lay.panel_w == pw and lay.panel_h == 9 * CP
    assert lay.width == 2 * lay.panel_x[0] + pw + 4 * (panel_gap(CP) + pw)
    with_caption = render_frame(**_scene(), fields=np.zeros((4, 9, 10)), cell_px=CP, caption="x")
    assert with_caption.shape[0] > img.shape[0]


def test_frame_panels_are_the_rgb_panels() -> None:
    s = _scene()
    fields = np.random.default_rng(3).random((4, 9, 10))
    img = render_frame(**s, fields=fields, cell_px=CP)
    lay = frame_layout((9, 10), CP)
    raw = render_rgb(**s, fields=fields, cell_px=CP)
    x0 = lay.panel_x[0]
    band = img[lay.panel_y : lay.panel_y + lay.panel_h, x0 : x0 + raw.shape[1]]
    assert np.array_equal(band, raw)


def test_frame_world_pixels() -> None:
    img, lay = _frame_scene()
    y0, x0 = lay.panel_y, lay.panel_x[0]

    def at(r: int, c: int) -> tuple[int, int, int]:
        y, x = _center(r, c)
        return _px(img, (y0 + y, x0 + x))

    assert at(0, 0) == COLORS["obstacle"]
    assert at(0, 9) == COLORS["victim"]
    assert at(8, 4) == COLORS["victim_found"]
    assert at(0, 9) != at(8, 4)
    assert at(4, 3) == COLORS["drone"]


def test_frame_labels_are_drawn() -> None:
    img, lay = _frame_scene()
    s = lay.text_scale
    names = ("world", *LAYER_NAMES)
    assert LAYER_NAMES == ("coverage", "victim", "risk", "comm")
    for x0, name in zip(lay.panel_x, names, strict=True):
        mask = text_mask(name, s)
        band = img[lay.label_y : lay.label_y + mask.shape[0], x0 : x0 + mask.shape[1]]
        # exactly the glyph pixels are ink, the rest is background
        assert (band[mask] == COLORS["text"]).all(), name
        assert (band[~mask] == COLORS["background"]).all(), name
    # label pixels differ from a plain (unlabelled) panel row: the label band is not blank
    band = img[lay.label_y : lay.label_y + text_mask("x", s).shape[0]]
    assert (band == COLORS["text"]).all(axis=2).sum() > 100


def test_frame_colour_bars_and_scale_text() -> None:
    img, lay = _frame_scene()
    for k in range(4):
        x0 = lay.panel_x[k + 1]
        bar = img[lay.bar_y, x0 : x0 + lay.panel_w]
        assert tuple(bar[0]) == tuple(HEAT_STOPS[0].astype(np.uint8))
        assert tuple(bar[-1]) == tuple(HEAT_STOPS[-1].astype(np.uint8))
        th = text_mask("0", lay.text_scale).shape[0]
        texts = img[lay.scale_y : lay.scale_y + th, x0 : x0 + lay.panel_w]
        assert (texts == COLORS["text"]).all(axis=2).any()
    # the coverage scale text says "max 2" (current maximum): compare with the mask
    label = "max " + format_scale(2.0)
    mask = text_mask(label, lay.text_scale)
    right = lay.panel_x[1] + lay.panel_w - 2 * lay.text_scale
    band = img[lay.scale_y : lay.scale_y + mask.shape[0], right - mask.shape[1] : right]
    assert np.array_equal((band == COLORS["text"]).all(axis=2), mask)


def test_frame_shared_scale() -> None:
    s = _scene()
    fields = np.zeros((4, 9, 10))
    fields[0, 4, 4] = 1.0
    lay = frame_layout((9, 10), CP)
    y, x = _center(4, 4)
    y += lay.panel_y
    x += lay.panel_x[1]
    own = render_frame(**s, fields=fields, cell_px=CP)
    assert _px(own, (y, x)) == tuple(int(v) for v in HEAT_STOPS[-1])
    shared = render_frame(**s, fields=fields, cell_px=CP, scales=np.array([2.0, 1, 1, 1]))
    assert _px(shared, (y, x)) == tuple(int(v) for v in HEAT_STOPS[2])  # half the scale
    # values above a fixed scale clip to the top colour
    clipped = render_frame(**s, fields=fields, cell_px=CP, scales=np.array([0.5, 1, 1, 1]))
    assert _px(clipped, (y, x)) == tuple(int(v) for v in HEAT_STOPS[-1])
    np.testing.assert_array_equal(layer_scales(fields, None), [1.0, 1.0, 1.0, 1.0])
    with pytest.raises(ValueError, match="scales"):
        render_frame(**s, fields=fields, scales=np.ones(3))


def test_font_covers_labels_digits_and_scale_texts() -> None:
    for text in (
        "world coverage victim risk comm",
        "0123456789",
        "max 1.23e+03 -4.5%",
        "step 10/500  victims 3/20  rl_only (x=1):",
    ):
        for ch in text:
            assert not np.array_equal(text_mask(ch), text_mask("?")) or ch == "?", ch
    assert text_mask("ab", 2).shape == (18, 22)
    assert text_width("ab", 2) == 22
    assert format_scale(0.0) == "0" and format_scale(12.345) == "12.3"
    assert format_scale(12345.0) == "1.23e+04" and format_scale(0.001) == "1.00e-03"
    # distinct glyphs for the letters and digits
    glyphs = {text_mask(c).tobytes() for c in "abcdefghijklmnopqrstuvwxyz0123456789"}
    assert len(glyphs) == 36


def test_heat_levels_quantise_colours() -> None:
    s = _scene()
    fields = np.random.default_rng(0).random((4, 9, 10))
    img = render_rgb(**s, fields=fields, cell_px=2, heat_levels=8)
    heat = img[:, 10 * 2 + panel_gap(2) :]
    allowed = {tuple(c) for c in colormap(np.arange(8) / 7)} | {COLORS["background"]}
    assert {tuple(c) for c in heat.reshape(-1, 3)} <= allowed


def test_env_rgb_array_is_the_labelled_frame() -> None:
    import stigmarl

    env = stigmarl.parallel_env("smoke", render_mode="rgb_array")
    env.reset(seed=0)
    img = env.render()
    lay = frame_layout((12, 12), default_cell_px((12, 12)), caption=True)
    assert img.shape == (lay.height, lay.width, 3) and img.dtype == np.uint8
    assert np.array_equal(img, engine_frame(env.engine))
    assert "human" in env.metadata["render_modes"]


# --------------------------------------------------------------------------- human mode
def test_human_mode_without_display_says_so(monkeypatch) -> None:
    import stigmarl

    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    env = stigmarl.parallel_env("smoke", render_mode="human")
    env.reset(seed=0)
    with pytest.raises(DisplayError) as info:
        env.render()
    msg = str(info.value)
    assert "\n" not in msg
    assert msg == (
        "render_mode='human' needs a display (DISPLAY is not set); use 'rgb_array' or 'ansi'"
    )
    env.close()


def test_check_display_rules() -> None:
    check_display({"DISPLAY": ":0"}, "linux")
    check_display({"WAYLAND_DISPLAY": "wayland-0"}, "linux")
    check_display({}, "darwin")
    check_display({}, "win32")
    with pytest.raises(DisplayError, match="needs a display"):
        check_display({}, "linux")


def test_human_window_refuses_a_non_interactive_backend(monkeypatch) -> None:
    import matplotlib

    monkeypatch.setenv("DISPLAY", ":99")
    monkeypatch.setattr(matplotlib, "get_backend", lambda: "agg")
    with pytest.raises(DisplayError, match="interactive matplotlib backend"):
        HumanWindow().show(np.zeros((4, 4, 3), dtype=np.uint8))
