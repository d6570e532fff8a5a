"""The ``calibrate`` CLI: strip, fit, eval, show, and every bad input (exit 2, one line,
no output file left behind)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from calibration.calfile import load_calibration
from calibration.cli import main
from calibration.floormap import FloorMap, FloorSpec, write_floor
from calibration.model import SignalModel, fit_calibration
from calibration.samples import read_samples, write_samples
from tests.calibration.synth import curve, draw, true_range

CALIBRATE = str(Path(sys.executable).parent / "calibrate")


def _write_synthetic(path: Path, seed: int = 0) -> None:
    s = draw(seed)
    write_samples(path, zip(s.gray, s.adc, s.patch, np.arange(len(s)) * 33.3, strict=True),
                  {"car": "12"})


def _run(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str, str]:
    rc = main(list(argv))
    out, err = capsys.readouterr()
    return rc, out, err


def test_fit_json_eval_show(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    csv = tmp_path / "samples.csv"
    _write_synthetic(csv)
    cal_path = tmp_path / "cal.toml"
    rc, out, _ = _run(capsys, "fit", str(csv), "--out", str(cal_path), "--json")
    assert rc == 0
    report = json.loads(out)
    assert {"range_max_gray", "sigma_adc", "rms_residual_adc", "samples"} <= report.keys()
    assert report["samples"] == 3300 and report["car_id"] == "12"
    assert abs(report["range_max_gray"] - true_range()[1]) <= 5
    assert abs(report["sigma_adc"] / 12 - 1) < 0.1
    assert 11 < report["rms_residual_adc"] < 13
    # the file predicts exactly what an in-process fit of the same samples predicts
    cal = load_calibration(cal_path)
    ref = fit_calibration(read_samples(csv))
    assert cal.knots_adc == ref.knots_adc and cal.range_max_gray == ref.range_max_gray
    rc, out, _ = _run(capsys, "eval", str(cal_path), "--gray", "0", "100.5", "200")
    ev = json.loads(out)
    assert ev["adc"] == ref.adc_from_gray([0, 100.5, 200]).tolist()
    assert ev["in_range"] == [True, True, False]
    assert abs(ev["adc"][1] - float(curve()(np.array(100.5)))) < 4
    rc, out, _ = _run(capsys, "eval", str(cal_path), "--adc", "300", "1000")
    ev = json.loads(out)
    g, _sat = ref.gray_from_adc([300, 1000])
    assert ev["gray"] == g.tolist() and ev["saturated"] == [False, True]
    # through a floor's map
    fm = FloorMap("log", 1e-3, 2.0)
    write_floor(tmp_path / "floor.toml", FloorSpec(tmp_path / "floor.png", "t", (140.0, 140.0),
                                                   (1400, 1400), fm))
    rc, out, _ = _run(capsys, "eval", str(cal_path), "--adc", "300", "--floor",
                      str(tmp_path / "floor.toml"))
    ev = json.loads(out)
    u, su, _ = SignalModel(ref, fm).u_from_adc([300.0])
    assert rc == 0 and ev["u"] == u.tolist() and ev["sigma_u"] == su.tolist()
    assert ev["u_saturation"] == SignalModel(ref, fm).u_saturation
    png = tmp_path / "curve.png"
    rc, _, _ = _run(capsys, "show", str(cal_path), "--out", str(png), "--samples", str(csv))
    img = cv2.imread(str(png))
    assert rc == 0 and img is not None and img.shape[0] > 300 and img.shape[1] > 500
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        "cal.toml", "curve.png", "floor.toml", "samples.csv"]


def test_strip_cli(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rc, _, err = _run(capsys, "strip", "--out", str(tmp_path / "s.png"), "--levels", "0:255:32")
    assert rc == 0 and "9 patches" in err
    assert (tmp_path / "s.toml").exists() and (tmp_path / "s.png").exists()
    rc, _, err = _run(capsys, "strip", "--out", str(tmp_path / "t.png"), "--levels", "0:300:8")
    assert rc == 2 and err.count("\n") == 1 and "0..255" in err
    assert not (tmp_path / "t.png").exists()


BAD_CSV = [
    ("empty", "", "empty file"),
    ("header_only", "gray,adc,patch,t_ms\n", "no samples"),
    ("missing_column", "gray,patch,t_ms\n0,0,1\n", ":1: missing column 'adc'"),
    ("extra_column", "gray,adc,patch,t_ms,x\n0,1,0,1\n", ":1: unexpected column 'x'"),
    ("missing_field", "gray,adc,patch,t_ms\n0,100,0,1\n8,140\n", ":3: 2 fields"),
    ("extra_field", "gray,adc,patch,t_ms\n0,100,0,1,5\n", ":2: 5 fields"),
    ("text", "gray,adc,patch,t_ms\n0,100,0,1\n0,high,0,2\n", ":3: adc 'high' is not a number"),
    ("nan", "gray,adc,patch,t_ms\nnan,100,0,1\n", ":2: gray 'nan' is not finite"),
    ("inf", "gray,adc,patch,t_ms\n0,-inf,0,1\n", ":2: adc '-inf' is not finite"),
    ("gray_high", "gray,adc,patch,t_ms\n0,100,0,1\n300,100,1,1\n", ":3: gray 300 outside 0..255"),
    ("gray_low", "gray,adc,patch,t_ms\n-0.5,100,0,1\n", ":2: gray -0.5 outside 0..255"),
    ("one_patch", "gray,adc,patch,t_ms\n" + "".join(f"64,{500 + i % 7},0,{i}\n" for i in range(50)),
     ": samples of one gray level only (64)"),
]


@pytest.mark.parametrize(("name", "text", "needle"), BAD_CSV, ids=[b[0] for b in BAD_CSV])
def test_fit_bad_input(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], name: str, text: str, needle: str
) -> None:
    csv = tmp_path / f"{name}.csv"
    csv.write_text(text)
    out = tmp_path / "cal.toml"
    rc, stdout, err = _run(capsys, "fit", str(csv), "--out", str(out), "--json")
    assert rc == 2 and stdout == ""
    assert err.startswith(f"calibrate: error: {csv}") and err.count("\n") == 1
    assert needle in err
    assert sorted(p.name for p in tmp_path.iterdir()) == [csv.name]  # no output, no temp file


def test_fit_failure_keeps_previous_cal(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    csv = tmp_path / "s.csv"
    csv.write_text("gray,adc\n0,1\n0,inf\n")
    out = tmp_path / "cal.toml"
    out.write_text("previous")
    rc, _, _ = _run(capsys, "fit", str(csv), "--out", str(out))
    assert rc == 2 and out.read_text() == "previous"
    rc, _, err = _run(capsys, "fit", str(tmp_path / "absent.csv"), "--out", str(out))
    assert rc == 2 and "absent.csv: cannot read" in err and out.read_text() == "previous"
    _write_synthetic(csv)
    rc, _, err = _run(capsys, "fit", str(csv), "--out", str(tmp_path / "no" / "cal.toml"))
    assert rc == 2 and err == (f"calibrate: error: {tmp_path / 'no' / 'cal.toml'}: cannot write: "
                               "No such file or directory\n")


def test_bad_cal_file_for_eval_and_show(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    csv = tmp_path / "s.csv"
    _write_synthetic(csv, 2)
    cal = tmp_path / "cal.toml"
    assert _run(capsys, "fit", str(csv), "--out", str(cal))[0] == 0
    text = cal.read_text()
    broken = tmp_path / "broken.toml"
    broken.write_text(text.replace("sigma_adc = ", "sigma = "))
    rc, out, err = _run(capsys, "eval", str(broken), "--gray", "10")
    assert rc == 2 and out == "" and err.count("\n") == 1
    assert f"{broken}: field 'noise.sigma_adc': missing" in err
    wrong = tmp_path / "wrong.toml"
    wrong.write_text(text.replace('car_id = "12"', "car_id = 12"))
    png = tmp_path / "c.png"
    rc, _, err = _run(capsys, "show", str(wrong), "--out", str(png))
    assert rc == 2 and f"{wrong}: field 'car_id': expected a string" in err
    assert not png.exists()
    rc, _, err = _run(capsys, "eval", str(cal), "--gray", "nan")
    assert rc == 2 and "--gray nan outside 0..255" in err
    rc, _, err = _run(capsys, "eval", str(cal), "--adc", "2000")
    assert rc == 2 and "--adc 2000 outside 0..1023" in err


def test_real_process_exit_codes(tmp_path: Path) -> None:
    csv = tmp_path / "bad.csv"
    csv.write_text("gray,adc,patch,t_ms\n0,100,0,1\n12,x,1,2\n")
    p = subprocess.run([CALIBRATE, "fit", str(csv), "--out", str(tmp_path / "cal.toml")],
                       capture_output=True, text=True, timeout=60)
    assert p.returncode == 2 and p.stdout == ""
    assert p.stderr == f"calibrate: error: {csv}:3: adc 'x' is not a number\n"
    assert not (tmp_path / "cal.toml").exists()
    p = subprocess.run([CALIBRATE, "fit"], capture_output=True, text=True, timeout=60)
    assert p.returncode == 2
