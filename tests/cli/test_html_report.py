"""The HTML fit report (`kitejax fit --html`, `kitejax report OUTDIR`): one
self-contained page built from a fit folder, checked as text and, where a Chromium
and playwright are installed, in a headless browser loaded offline (every image
decoded, the tables present). `KITEJAX_SCREENSHOTS=DIR` saves its screenshot."""

from __future__ import annotations

import base64
import json
import os
import pathlib
import re
import shutil

import pytest

from kitejax.cli._main import main
from kitejax.identify._html import REPORT_NAME, html_report, write_html_report

ROOT = pathlib.Path(__file__).resolve().parents[2]
SYSTEM = ROOT / "data/systems/descent_drop.toml"
COMMAND = "kitejax fit LOG --system S --free 'C_x[const]' --tie 'a=<b>'"


def _png(path: pathlib.Path, title: str) -> None:
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(3, 2))
    ax.plot([0, 1, 2], [1, 3, 2])
    ax.set_title(title)
    fig.savefig(path, dpi=60)
    plt.close(fig)


def _fit_folder(tmp_path: pathlib.Path) -> pathlib.Path:
    """A fit folder as `kitejax fit` leaves it: fit.json (one channel a misfit),
    recovery.json, two figures and a user's PNG that the manifest does not list."""
    out = tmp_path / "fit"
    out.mkdir()
    summary = {
        "status": "converged", "verdict": "misfit", "misfit": True,
        "message": "relative cost change below tolerance", "converged": True,
        "cost": 812.5, "gradient_cosine": 1e-5, "iterations": 3,
        "model_evaluations": 9, "wall_time_s": 2.5, "system": "PointMassDescent",
        "records": [{"source": "data/virtual/descent_drop/log.csv", "y0": [0, 0, 0]}],
        "parameters": [
            {"name": "main.CdS", "kind": "system", "value": 11.5, "start": 10.0,
             "std": 0.25, "std_coloured": 0.5, "ci95": [10.5, 12.5]},
            {"name": "y0[2]", "kind": "y0", "value": -1500.2, "start": -1500.0,
             "std": 0.2, "std_coloured": 0.2, "ci95": [-1500.6, -1499.8]},
            {"name": "baro.bias[0]", "kind": "measurement", "value": 0.3,
             "start": 0.0, "std": 0.1, "std_coloured": 0.1, "ci95": [0.1, 0.5],
             "on_bound": "upper"},
        ],
        "fixed_parameters": ["mass", "drogue.CdS"],
        "fitted": {"system": {"mass": 25.0, "drogue.CdS": 0.7}},
        "warnings": ["a fit warning"],
        "channels": [{"record": 0, "channel": "baro", "kind": "altitude",
                      "component": "h", "unit": "m", "n": 100}],
        "adequacy": {
            "misfit": True, "summary": "the model does not explain baro",
            "criteria": {"rms_factor": 3.0},
            "channels": [
                {"record": 0, "channel": "baro", "component": "h", "unit": "m",
                 "n": 100, "rms": 4.0, "sigma_stated": 0.5, "sigma_fit": 4.0,
                 "ratio": 8.0, "r2": 0.9, "tic": 0.01, "lag1": 0.95, "q": 900.0,
                 "q_99": 37.6, "explained": False, "single": True,
                 "reasons": ["RMS 8 times the stated noise"]},
                {"record": 0, "channel": "gnss_pos", "component": "N", "unit": "m",
                 "n": 100, "rms": 0.8, "sigma_stated": 0.8, "sigma_fit": 0.8,
                 "ratio": 1.0, "r2": 1.0, "tic": 0.002, "lag1": 0.0, "q": 20.0,
                 "q_99": 37.6, "explained": True, "reasons": []},
            ],
        },
        "convergence_log": [{"outer": 0, "step": i, "cost": c, "accepted": True}
                            for i, c in enumerate((5000.0, 1200.0, 812.5))],
        "correlation": {"names": ["main.CdS", "y0[2]", "baro.bias[0]"],
                        "matrix": [[1, 0.95, 0], [0.95, 1, 0], [0, 0, 1]],
                        "flagged": [{"a": "main.CdS", "b": "y0[2]", "r": 0.95}]},
        "identifiability": {"condition_number": 42.0, "null_directions": [],
                            "warnings": ["'y0[2]' is poorly determined"],
                            "combinations": []},
        "inputs": {"system": str(SYSTEM)},
    }  # fmt: skip
    (out / "fit.json").write_text(json.dumps(summary))
    (out / "recovery.json").write_text(json.dumps([
        {"name": "main.CdS", "estimate": 11.5, "truth": 12.0, "std": 0.5, "z": -1.0},
        {"name": "y0[2]", "estimate": -1500.2, "truth": -1500.0, "std": 0.2,
         "z": -1.0},
        {"name": "baro.bias[0]", "estimate": 0.3, "truth": None, "std": 0.1,
         "z": None},
    ]))  # fmt: skip
    for name in ("fit.png", "correlation.png", "holiday.png"):
        _png(out / name, name)
    (out / ".kitejax-manifest.json").write_text(json.dumps({
        "written_by": "kitejax",
        "files": {n: {} for n in ("fit.json", "recovery.json", "fit.png",
                                  "correlation.png")},
    }))  # fmt: skip
    return out


def _rows(page: str, cls: str) -> list[list[str]]:
    """The body rows of the table of class `cls`, as text cells."""
    table = re.search(rf'<table class="{cls}">(.*?)</table>', page, re.S).group(1)
    body = table.split("<tbody>")[1]
    return [
        [re.sub(r"<[^>]+>", " ", c).split() for c in re.findall(r"<td[^>]*>(.*?)</td>",
                                                                 tr, re.S)]
        for tr in re.findall(r"<tr[^>]*>(.*?)</tr>", body, re.S)
    ]  # fmt: skip


def test_the_page_holds_the_fit_and_loads_nothing(tmp_path):
    out = _fit_folder(tmp_path)
    page = html_report(out, command=COMMAND)
    # self-contained: no resource from the network, the figures embedded
    assert not re.search(r'(src|href)="(https?:)?//', page)
    imgs = re.findall(r'<img alt="([^"]+)" src="data:image/png;base64,([^"]+)"', page)
    assert [a for a, _ in imgs] == ["fit.png", "correlation.png"]  # not the user's
    for name, data in imgs:
        assert base64.b64decode(data) == (out / name).read_bytes()
    # the parameter table: estimate, standard errors, unit, truth and z
    rows = {r[0][0]: r for r in _rows(page, "parameters")}
    assert rows["main.CdS"][1:] == [["11.5"], ["0.25"], ["0.5"], ["[10.5,", "12.5]"],
                                    ["m²"], ["10"], ["12"], ["-1.00"]]  # fmt: skip
    assert rows["y0[2]"][5] == ["m"]  # the state's unit
    assert rows["baro.bias[0]"][5] == ["m"]  # the channel's unit
    assert "upper" in " ".join(rows["baro.bias[0]"][0])  # on its bound, said
    # adequacy: the misfit channel marked, with its reason
    adq = _rows(page, "adequacy")
    assert adq[0][0] == ["baro"] and ["not", "explained"] == adq[0][11]
    assert '<tr class="bad"><td class="l">baro</td>' in page
    assert "the model does not explain baro" in page and "verdict misfit" in page
    # fixed parameters with their values, warnings, correlations, the command
    assert "drogue.CdS</td><td>0.7</td>" in page
    assert "a fit warning" in page and "poorly determined" in page
    assert 'main.CdS</td><td class="l">y0[2]</td><td>+0.950' in page
    assert "--tie &#x27;a=&lt;b&gt;&#x27;" in page  # escaped, not markup
    assert "<svg" in page and "log scale" in page  # the cost history


def test_report_verb_writes_once_and_keeps_foreign_files(tmp_path, capsys):
    out = _fit_folder(tmp_path)
    assert main(["report", str(out), "--html"]) == 0
    path = out / REPORT_NAME
    assert path.is_file() and "kitejax fit" in path.read_text()
    manifest = json.loads((out / ".kitejax-manifest.json").read_text())
    assert REPORT_NAME in manifest["files"]
    assert main(["report", str(out)]) == 0  # its own file: replaced without --force
    other = tmp_path / "other"
    shutil.copytree(out, other)
    (other / REPORT_NAME).write_text("mine")
    capsys.readouterr()
    assert main(["report", str(other)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "report.html" in err and "--force" in err
    assert (other / REPORT_NAME).read_text() == "mine"


def test_report_of_a_folder_without_a_fit_is_exit_2(tmp_path, capsys):
    assert main(["report", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "no fit.json" in err and str(tmp_path) in err


# ------------------------------------------------------------ headless browser
def _browser() -> str | None:
    for name in ("chromium", "chromium-browser", "google-chrome", "chrome"):
        path = shutil.which(name)
        if path:
            return path
    return None


def check_in_browser(html_path: pathlib.Path, screenshot: pathlib.Path | None):
    """Load the page offline in headless Chromium; returns (images as (alt,
    naturalWidth), table classes, requests other than the page itself)."""
    sync_api = pytest.importorskip("playwright.sync_api", reason="playwright absent")
    exe = _browser()
    if exe is None:
        pytest.skip("no Chromium installed (apt-get install chromium)")
    requests: list[str] = []

    def route(r):
        url = r.request.url
        if url != html_path.as_uri():
            requests.append(url)
        if url.startswith(("file:", "data:")):
            r.continue_()
        else:
            r.abort()

    with sync_api.sync_playwright() as p:
        browser = p.chromium.launch(executable_path=exe, args=["--no-sandbox"])
        try:
            page = browser.new_page(viewport={"width": 1280, "height": 900})
            page.set_default_timeout(180_000)  # a busy machine renders slowly
            page.route("**/*", route)
            page.goto(html_path.as_uri(), wait_until="load")
            images = page.evaluate(
                "Array.from(document.images).map(i => [i.alt, i.complete ? "
                "i.naturalWidth : 0])"
            )
            tables = page.evaluate(
                "Array.from(document.querySelectorAll('table')).map(t => t.className)"
            )
            if screenshot is not None:
                page.screenshot(path=str(screenshot), full_page=True)
        finally:
            browser.close()
    return images, tables, [u for u in requests if not u.startswith("data:")]


def test_the_page_in_a_headless_browser(tmp_path):
    out = _fit_folder(tmp_path)
    path = pathlib.Path(write_html_report(out, command=COMMAND))
    shots = os.environ.get("KITEJAX_SCREENSHOTS")
    shot = pathlib.Path(shots) / "html_report_test.png" if shots else None
    if shot is not None:
        shot.parent.mkdir(parents=True, exist_ok=True)
    images, tables, requests = check_in_browser(path, shot)
    assert [a for a, _ in images] == ["fit.png", "correlation.png"]
    assert all(w > 0 for _, w in images), images  # every image decoded
    assert "parameters" in tables and "adequacy" in tables
    assert requests == []  # nothing fetched beyond the page
    if shot is not None:
        assert shot.stat().st_size > 0


@pytest.mark.slow
def test_fit_html_end_to_end(tmp_path, monkeypatch, capsys):
    """`kitejax fit ... --html` on the bundled descent drop: the page of the real fit
    names every free parameter with its unit and the recovery, and keeps the command
    line (also in fit.json, for `kitejax report`)."""
    monkeypatch.chdir(ROOT)
    out = tmp_path / "fit"
    argv = ["fit", "data/virtual/descent_drop", "--system",
            "data/virtual/descent_drop/design.toml", "--out", str(out), "--html",
            "--quiet"]  # fmt: skip
    assert main(argv) == 0, capsys.readouterr().err
    page = (out / REPORT_NAME).read_text(encoding="utf-8")
    summary = json.loads((out / "fit.json").read_text())
    assert summary["command"].startswith("kitejax fit data/virtual/descent_drop")
    assert "--html" in summary["command"] and summary["command"] in page
    rows = {r[0][0]: r for r in _rows(page, "parameters")}
    assert set(rows) == {p["name"] for p in summary["parameters"]}
    assert rows["main.CdS"][5] == ["m²"] and rows["wind.direction_deg"][5] == ["deg"]
    assert len(rows["main.CdS"]) == 9  # with the truth and the error in std
    imgs = re.findall(r'<img alt="([^"]+)"', page)
    assert {"fit.png", "residuals.png", "correlation.png"} <= set(imgs)
