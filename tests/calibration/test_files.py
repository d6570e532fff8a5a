"""cal.toml, the samples CSV and strip.toml: round trips, validation, atomic writes."""

from __future__ import annotations

import os
import tomllib
from pathlib import Path

import cv2
import numpy as np
import pytest
import tomli_w

from calibration import atomic
from calibration.calfile import (
    calibration_to_dict,
    dumps_calibration,
    load_calibration,
    save_calibration,
)
from calibration.errors import CalibrationError
from calibration.model import fit_calibration
from calibration.samples import format_samples, parse_samples, read_samples, write_samples
from calibration.strip import layout, load_strip, parse_levels, render, write_strip
from tests.calibration.synth import draw


@pytest.fixture(scope="module")
def cal_doc() -> dict[str, object]:
    return calibration_to_dict(fit_calibration(draw(7), car_id="3", date="2026-12-13T11:00:00Z"))


def test_fit_save_load_identical_predictions(tmp_path: Path) -> None:
    cal = fit_calibration(draw(7), car_id="3", date="2026-12-13T11:00:00Z")
    path = tmp_path / "cal.toml"
    save_calibration(path, cal)
    back = load_calibration(path)
    assert back == cal  # every field, bit for bit
    g = np.linspace(0, 255, 1021)
    a = np.linspace(0, 1023, 2047)
    assert np.array_equal(back.adc_from_gray(g), cal.adc_from_gray(g))
    assert np.array_equal(back.slope(g), cal.slope(g))
    assert np.array_equal(back.sigma_gray(g), cal.sigma_gray(g))
    for x, y in zip(back.gray_from_adc(a), cal.gray_from_adc(a), strict=True):
        assert np.array_equal(x, y)
    # saving the loaded one gives the same bytes
    assert dumps_calibration(back) == path.read_text()
    assert [p.name for p in tmp_path.iterdir()] == ["cal.toml"]


def _drop(doc: dict[str, object], dotted: str) -> dict[str, object]:
    d = tomllib.loads(tomli_w.dumps(doc))
    *parents, last = dotted.split(".")
    t = d
    for k in parents:
        t = t[k]
    del t[last]
    return d


def _set(doc: dict[str, object], dotted: str, value: object) -> dict[str, object]:
    d = tomllib.loads(tomli_w.dumps(doc))
    *parents, last = dotted.split(".")
    t = d
    for k in parents:
        t = t[k]
    t[last] = value
    return d


@pytest.mark.parametrize(
    "dotted", ["format", "date", "car_id", "curve", "curve.gray", "curve.adc", "curve.model",
               "range.max_gray", "range.min_gray", "range.slope_threshold", "noise.sigma_adc",
               "noise", "samples.total", "patches"],
)
def test_cal_missing_field_named(tmp_path: Path, cal_doc: dict[str, object], dotted: str) -> None:
    path = tmp_path / "cal.toml"
    path.write_text(tomli_w.dumps(_drop(cal_doc, dotted)))
    with pytest.raises(CalibrationError) as exc:
        load_calibration(path)
    assert str(exc.value) == f"{path}: field '{dotted}': missing"


@pytest.mark.parametrize(
    ("dotted", "value", "needle"),
    [
        ("noise.sigma_adc", "12", "expected a number, got a string"),
        ("noise.sigma_adc", -1.0, "must be positive"),
        ("noise.sigma_adc", float("nan"), "must be finite"),
        ("car_id", 7, "expected a string, got an integer"),
        ("format", 2, "unsupported format 2"),
        ("format", "1", "expected an integer"),
        ("samples.total", 1.5, "expected an integer"),
        ("range.max_gray", True, "expected a number, got a boolean"),
        ("range.max_gray", 300.0, "must lie within the knots"),
        ("curve.gray", "0,8", "expected an array of numbers"),
        ("curve.gray", [*range(0, 248, 8), 250.0, 248.0], "strictly increasing"),
        ("curve.adc", [1.0, 2.0], "has 2 values"),
        ("curve.model", "spline", "unknown model"),
        ("noise", 12.0, "expected a table"),
        ("samples.patches", 5, "says 5"),
    ],
)
def test_cal_wrong_field_named(
    tmp_path: Path, cal_doc: dict[str, object], dotted: str, value: object, needle: str
) -> None:
    path = tmp_path / "cal.toml"
    path.write_text(tomli_w.dumps(_set(cal_doc, dotted, value)))
    with pytest.raises(CalibrationError) as exc:
        load_calibration(path)
    msg = str(exc.value)
    assert msg.startswith(f"{path}: field '{dotted}")
    assert needle in msg and "\n" not in msg


def test_cal_element_and_syntax_errors(tmp_path: Path, cal_doc: dict[str, object]) -> None:
    path = tmp_path / "cal.toml"
    d = _set(cal_doc, "curve.adc", ["x", *list(cal_doc["curve"]["adc"])[1:]])  # type: ignore[index]
    path.write_text(tomli_w.dumps(d))
    with pytest.raises(CalibrationError, match=r"field 'curve\.adc\[0\]': expected a number"):
        load_calibration(path)
    path.write_text("format = 1\ndate = \n")
    with pytest.raises(CalibrationError, match=r"cal\.toml: invalid TOML: .*line 2"):
        load_calibration(path)
    with pytest.raises(CalibrationError, match="cannot read"):
        load_calibration(tmp_path / "absent.toml")


GOOD = "# car=5\ngray,adc,patch,t_ms\n0,100,0,1\n0,104,0,2.5\n128.25,600,1,3\n128.25,590,1,41233.3\n"


def test_samples_parse_and_format_round_trip(tmp_path: Path) -> None:
    s = parse_samples(GOOD, "s.csv")
    assert s.meta == {"car": "5"}
    assert s.gray.tolist() == [0, 0, 128.25, 128.25] and s.adc.tolist() == [100, 104, 600, 590]
    assert s.patch.tolist() == [0, 0, 1, 1] and s.t_ms is not None
    rows = list(zip(s.gray, s.adc, s.patch, s.t_ms, strict=True))
    assert format_samples(rows, s.meta) == GOOD
    p = tmp_path / "s.csv"
    write_samples(p, rows, s.meta)
    again = read_samples(p)
    assert again.adc.tolist() == s.adc.tolist() and again.meta == s.meta
    # columns in any order, patch and t_ms optional (one patch per gray then)
    s2 = parse_samples("adc,gray\n100,0\n104,0\n600,128\n\n", "s.csv")
    assert s2.patch.tolist() == [0, 0, 1] and s2.t_ms is None


@pytest.mark.parametrize(
    ("text", "where", "needle"),
    [
        ("", "s.csv: ", "empty file"),
        ("# only a comment\n\n", "s.csv: ", "empty file"),
        ("gray,adc,patch,t_ms\n", "s.csv: ", "no samples"),
        ("gray,patch\n0,0\n", "s.csv:1: ", "missing column 'adc'"),
        ("gray,adc,patch,t_ms,temp\n", "s.csv:1: ", "unexpected column 'temp'"),
        ("gray,adc,adc\n", "s.csv:1: ", "column 'adc' appears twice"),
        ("gray,adc,patch,t_ms\n0,100,0,1\n0,100,0\n", "s.csv:3: ", "3 fields, the header has 4"),
        ("gray,adc,patch,t_ms\n0,100,0,1,9\n", "s.csv:2: ", "5 fields, the header has 4"),
        ("gray,adc,patch,t_ms\n0,abc,0,1\n", "s.csv:2: ", "adc 'abc' is not a number"),
        ("gray,adc,patch,t_ms\nblack,100,0,1\n", "s.csv:2: ", "gray 'black' is not a number"),
        ("gray,adc,patch,t_ms\n0,nan,0,1\n", "s.csv:2: ", "adc 'nan' is not finite"),
        ("gray,adc,patch,t_ms\n0,100,0,inf\n", "s.csv:2: ", "t_ms 'inf' is not finite"),
        ("gray,adc,patch,t_ms\n-1,100,0,1\n", "s.csv:2: ", "gray -1 outside 0..255"),
        ("gray,adc,patch,t_ms\n0,1,0,1\n256,100,0,1\n", "s.csv:3: ", "gray 256 outside 0..255"),
        ("gray,adc,patch,t_ms\n0,1024,0,1\n", "s.csv:2: ", "adc 1024 outside 0..1023"),
        ("gray,adc,patch,t_ms\n0,10,1.5,1\n", "s.csv:2: ", "patch '1.5' is not an integer"),
        ("gray,adc,patch,t_ms\n0,10,-2,1\n", "s.csv:2: ", "patch -2 is negative"),
    ],
)
def test_samples_errors_name_file_and_line(text: str, where: str, needle: str) -> None:
    with pytest.raises(CalibrationError) as exc:
        parse_samples(text, "s.csv")
    msg = str(exc.value)
    assert msg.startswith(where) and needle in msg and "\n" not in msg


def test_atomic_write_leaves_old_file_on_failure(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    target = tmp_path / "cal.toml"
    target.write_text("old")

    def boom(src: str, dst: str) -> None:
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(atomic.os, "replace", boom)
    with pytest.raises(CalibrationError, match=r"cal\.toml: cannot write: No space left"):
        atomic.write_text_atomic(target, "new")
    assert target.read_text() == "old"
    assert os.listdir(tmp_path) == ["cal.toml"]


def test_levels() -> None:
    assert parse_levels("0:255:8") == (*range(0, 256, 8), 255)
    assert len(parse_levels("0:255:8")) == 33
    assert parse_levels("0:32:16") == (0, 16, 32)
    assert parse_levels("10,200") == (10, 200)
    for bad in ("0:255", "0:300:8", "0:255:0", "a:b:c", "5,5", "9:1:1", "-8:0:8"):
        with pytest.raises(CalibrationError, match="--levels"):
            parse_levels(bad)


def test_strip_layout_render_and_reload(tmp_path: Path) -> None:
    levels = parse_levels("0:255:8")
    strip = layout(levels, image="strip.png")
    rects = [p.rect for p in strip.patches]
    assert [p.gray for p in strip.patches] == list(levels)
    for x0, y0, x1, y1 in rects:
        assert 0 < x0 < x1 < 140 and 0 < y0 < y1 < 140 and x1 - x0 == pytest.approx(12.0)
    for i, a in enumerate(rects):  # no two patches overlap
        for b in rects[i + 1:]:
            assert a[2] <= b[0] or b[2] <= a[0] or a[3] <= b[1] or b[3] <= a[1]
    img = render(strip, "title")
    assert img.shape == (1400, 1400) and img.dtype == np.uint8
    for p in strip.patches:  # every pixel of each patch has the patch's gray
        x0, y0, x1, y1 = p.rect
        inner = img[round((140 - y1) * 10) + 1: round((140 - y0) * 10) - 1,
                    round(x0 * 10) + 1: round(x1 * 10) - 1]
        assert inner.size > 100 and np.all(inner == p.gray)
    write_strip(tmp_path / "strip.png", tmp_path / "strip.toml", strip, "title")
    back = load_strip(tmp_path / "strip.toml")
    assert back == strip
    png = cv2.imread(str(tmp_path / "strip.png"), cv2.IMREAD_GRAYSCALE)
    assert png is not None and np.array_equal(png, img)
    doc = tomllib.loads((tmp_path / "strip.toml").read_text())
    assert doc["format"] == 1 and doc["image"] == "strip.png" and doc["pixels"] == [1400, 1400]
    assert doc["size"] == [140.0, 140.0] and doc["arena"] == "calibration-strip"


def test_strip_too_many_patches_and_bad_toml(tmp_path: Path) -> None:
    with pytest.raises(CalibrationError, match="do not fit"):
        layout(parse_levels("0:255:1"))
    p = tmp_path / "strip.toml"
    p.write_text('format = 1\nimage = "s.png"\nsize = [140.0, 140.0]\npixels = [1400, 1400]\n'
                 "[[patches]]\ngray = 300\nrect = [0.0, 0.0, 1.0, 1.0]\n")
    with pytest.raises(CalibrationError, match=r"field 'patches\[0\]\.gray'"):
        load_strip(p)
    p.write_text('format = 1\nimage = "s.png"\nsize = [140.0, 140.0]\npixels = [1400, 1400]\n')
    with pytest.raises(CalibrationError, match="field 'patches': missing"):
        load_strip(p)


def test_strip_is_a_floor_for_the_emulator(tmp_path: Path) -> None:
    # The emulator reads the strip with its own floor parser; its sensor at each patch centre
    # sees the patch's gray.
    from firmware_sim.config import load_floor
    from firmware_sim.sensor import FloorSensor

    strip = layout(parse_levels("0:255:32"), image="strip.png")
    write_strip(tmp_path / "strip.png", tmp_path / "strip.toml", strip)
    sensor = FloorSensor(load_floor(tmp_path / "strip.toml"))
    for p in strip.patches:
        assert sensor.gray_at(*p.center) == pytest.approx(p.gray, abs=1e-3)
