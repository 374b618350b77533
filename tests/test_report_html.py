"""report.html of `bundle --report` and `locate --report`: its numbers are the summary's, and in a
real headless browser (Debian's chromium) it loads without a console message and every figure
draws its data."""

from __future__ import annotations

import contextlib
import csv
import io
import json
import math
import re
import shutil
import subprocess
from html.parser import HTMLParser
from pathlib import Path

import numpy as np
import pytest
from scipy import stats

from gtsam_mig.cli import main
from gtsam_mig.io import datasets

TRIPLET = Path(__file__).parent / "data" / "pleiades" / "triplet"
pytestmark = [pytest.mark.filterwarnings("ignore::UserWarning")]
#: The marker the test's own script logs, proving that console messages are captured.
MARKER = "gtsam-mig-report-test"
#: Written into a copy of the page: the figures' boxes and the page height, for the screenshot.
MEASURE = ("<script>console.log('" + MARKER + "');document.body.setAttribute('data-boxes', JSON.stringify({height: "
           "document.documentElement.scrollHeight, figures: [...document.querySelectorAll('figure.fig svg')].map(e => "
           "{const r = e.getBoundingClientRect(); return [e.parentNode.id, r.left, r.top, r.width, r.height];})}));"
           "</script></body>")


class _Page(HTMLParser):
    """The number spans, JSON blocks and figures of a page."""

    def __init__(self, text: str):
        super().__init__()
        self.spans: list[tuple[dict, str]] = []
        self.blocks: dict[str, object] = {}
        self.figures: list[str] = []
        self.body: dict = {}
        self._span: dict | None = None
        self._script: str | None = None
        self._text: list[str] = []
        self.feed(text)

    def handle_starttag(self, tag, attrs):
        attrs = dict(attrs)
        if tag == "span" and attrs.get("class") == "num":
            self._span, self._text = attrs, []
        elif tag == "script" and attrs.get("type") == "application/json":
            self._script, self._text = attrs["id"], []
        elif tag == "figure":
            self.figures.append(attrs["id"])
        elif tag == "body":
            self.body = attrs

    def handle_data(self, data):
        self._text.append(data)

    def handle_endtag(self, tag):
        if tag == "span" and self._span is not None:
            self.spans.append((self._span, "".join(self._text)))
            self._span = None
        elif tag == "script" and self._script is not None:
            self.blocks[self._script] = json.loads("".join(self._text))
            self._script = None


def _null(value):
    """JSON's view of a value: non-finite floats are null."""
    if isinstance(value, dict):
        return {k: _null(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_null(v) for v in value]
    return None if isinstance(value, float) and not math.isfinite(value) else value


def check_numbers(page: _Page) -> set[str]:
    """Every number span shows its block's value at its key in its format; returns the keys shown."""
    assert len(page.spans) > 20
    shown = set()
    for attrs, text in page.spans:
        value = page.blocks[attrs["data-src"]]
        for k in attrs["data-key"].split("/"):
            value = value[int(k)] if isinstance(value, list) else value[k]
        expected = "yes" if value is True else "no" if value is False else "–" if value is None else format(value, attrs["data-fmt"])
        assert text == expected, attrs
        shown.add(f"{attrs['data-src']}:{attrs['data-key']}")
    return shown


def _csv_value(text: str):
    if text == "":
        return None
    for kind in (int, float):
        try:
            return kind(text)
        except ValueError:
            pass
    return text


def check_bundle_page(page: _Page, out: Path, printed: dict) -> None:
    """The blocks are summary.json, residuals.csv and points.csv; the derived figures follow from them."""
    summary = json.loads((out / "summary.json").read_text())
    assert page.blocks["summary"] == _null(summary) == _null(printed)
    for name in ("residuals", "points"):
        with (out / f"{name}.csv").open() as handle:
            rows = list(csv.reader(handle))
        block = page.blocks[name]
        assert block["header"] == rows[0] and len(block["rows"]) == len(rows) - 1
        for row, shown in zip(rows[1:], block["rows"]):
            assert [_csv_value(v) for v in row] == [None if v == "" else v for v in shown]
    residuals = list(csv.DictReader((out / "residuals.csv").open()))
    derived = page.blocks["derived"]
    for image, d in zip(summary["images"], derived["images"]):
        mine = [r for r in residuals if r["image"] == image["image"]]
        assert d["rejected"] == sum(r["status"] == "rejected" for r in mine)
        assert d["min_p_value_in_fit"] == min(float(r["p_value"]) for r in mine if r["status"] == "inlier" and r["dof"] != "0")
    points = [r for r in csv.DictReader((out / "points.csv").open()) if r["inlier"] == "1" and r["ce90"]]
    assert derived["ce90_min_m"] == min(float(r["ce90"]) for r in points)
    assert derived["ce90_max_m"] == max(float(r["ce90"]) for r in points)
    # the summary carries the global test (gtsam-mig bundle's own): the page shows its p-value, not one of its own
    assert "global_p_value" not in derived
    assert summary["global_test"]["p_value"] == pytest.approx(stats.chi2.sf(summary["reference_variance"] * summary["dof"],
                                                                            summary["dof"]))

    components = [d["variance_component"] for d in derived["images"]]  # shares of the fit's chi-square and dof
    assert sum(c["omega"] for c in components) <= summary["reference_variance"] * summary["dof"] * (1 + 1e-9)
    assert sum(c["redundancy"] for c in components) <= summary["dof"]
    shown = check_numbers(page)
    assert {"summary:reference_variance", "summary:dof", "summary:global_test/p_value", "summary:rejected_observations",
            "summary:reliability/max_undetectable_shift_m", "summary:reliability/untestable_tie_points"} <= shown
    assert {f"summary:images/{i}/inliers" for i in range(3)} <= shown
    assert {f"summary:gcp_report/{g}/ce90_m" for g in range(len(summary["gcp_report"]))} <= shown
    status = page.blocks["residuals"]["header"].index("status")
    statistic = page.blocks["residuals"]["header"].index("statistic")
    rejected = [k for k, r in enumerate(page.blocks["residuals"]["rows"]) if r[status] != "inlier"]
    assert len(rejected) == (summary["rejected_observations"] + summary["dropped_with_their_point"]
                             + summary["unresolved_observations"] + summary["implausible_observations"]) > 0
    assert {f"residuals:rows/{k}/{statistic}" for k in rejected} <= shown
    assert set(page.figures) == {"fig-residuals-img_01", "fig-residuals-img_02", "fig-residuals-img_03", "fig-law-hist-dof1",
                                 "fig-law-hist-dof2", "fig-law-qq", "fig-map"}


def check_locate_page(page: _Page, printed: dict) -> None:
    assert page.blocks["summary"] == _null(printed)
    shown = check_numbers(page)
    assert {"summary:reference_variance", "summary:dof", "summary:reference_variance_p_value", "summary:ce90", "summary:le90",
            "summary:reliability/max_undetectable_shift_m"} <= shown
    assert {f"summary:standardized_residuals/{i}/1" for i in printed["residuals"]} <= shown
    assert {f"summary:reliability/images/{k}/mdb_px" for k in range(len(printed["reliability"]["images"]))} <= shown
    assert set(page.figures) >= {"fig-ellipse", "fig-image-residuals", "fig-law-hist", "fig-law-qq"}


@pytest.fixture(scope="module")
def bundle_run(tmp_path_factory):
    """`bundle --report` on the triplet crops: real matches (few features, to be quick) and two GCPs."""
    pytest.importorskip("rasterio")
    pytest.importorskip("cv2")
    from gtsam_mig.geometry.control import GroundControlPoint
    from gtsam_mig.imagery.matching import match_images
    from gtsam_mig.io.gcp import write_gcp_file
    from gtsam_mig.io.geotiff import open_geotiff
    from gtsam_mig.io.tiepoints import write_tiepoints

    folder = tmp_path_factory.mktemp("bundle_report")
    paths = [TRIPLET / f"img_0{k}.tif" for k in (1, 2, 3)]
    images = [open_geotiff(p) for p in paths]
    ties, _ = match_images(images, (100.0, 300.0), epipolar_threshold=3.0, max_features=500)
    gcps = []
    for j, pixel in enumerate(([80.0, 90.0], [240.0, 220.0])):
        lon, lat, _ = images[1].rpc.image_to_ground(np.array(pixel), 200.0)
        measured = np.array([im.rpc.ground_to_image(np.array([lon, lat, 200.0])) for im in images])
        gcps.append(GroundControlPoint(f"g{j}", lat, lon, 200.0, np.full(3, 0.5), tuple(p.stem for p in paths), measured,
                                       np.full((3, 2), 0.3)))
    out = folder / "run"
    argv = ["bundle", *map(str, paths), "--ties", str(write_tiepoints(folder / "ties.csv", ties)), "--gcp",
            str(write_gcp_file(folder / "control.gcp", gcps)), "--assumed-bias-m", "4", "--assumed-rand-m", "0.3",
            "--out", str(out), "--json", "--report"]
    with contextlib.redirect_stdout(io.StringIO()) as printed:
        assert main(argv) == 0
    return out, json.loads(printed.getvalue())


def test_bundle_report_shows_the_summary(bundle_run):
    out, printed = bundle_run
    text = (out / "report.html").read_text(encoding="utf-8")
    assert not re.search(r"(?<![\w-])(?:src|href)\s*=|url\((?!#)|@import", text)  # self-contained: nothing to fetch
    check_bundle_page(_Page(text), out, printed)
    clips = re.findall(r'<clipPath id="([^"]+)"', text)
    assert len(clips) == 7 == len(set(clips))  # each plot clipped to its own frame


def test_locate_report_shows_the_json(tmp_path, capsys):
    log = datasets.data_path("hourmig10.txt")
    for extra in ([], ["--robust"]):
        page_path = tmp_path / f"locate{len(extra)}.html"
        assert main(["locate", str(log), "--json", "--report", str(page_path), *extra]) == 0
        printed = json.loads(capsys.readouterr().out)
        page = _Page(page_path.read_text(encoding="utf-8"))
        check_locate_page(page, printed)
    assert {f"summary:robust/images/{k}/p_value" for k in range(10)} <= check_numbers(page)
    # a blundered image: --robust rejects it, and the page lists it with its withheld test
    from dataclasses import replace

    from gtsam_mig.io.observation_file import observation_document

    observations = datasets.reference_log10().observations()
    blundered = [replace(o, measurement=o.measurement + [60.0, -40.0]) if k == 4 else o for k, o in enumerate(observations)]
    document = tmp_path / "blunder.json"
    document.write_text(json.dumps(observation_document(blundered, observations[0].sensor.crs)))
    assert main(["locate", str(document), "--robust", "--json", "--report", str(tmp_path / "blunder.html")]) == 0
    printed = json.loads(capsys.readouterr().out)
    text = (tmp_path / "blunder.html").read_text(encoding="utf-8")
    page = _Page(text)
    check_locate_page(page, printed)
    rejected = printed["robust"]["rejected"]
    assert [r["image_id"] for r in rejected] == [observations[4].image_id] and f"Rejected images: {observations[4].image_id}" in text
    k = next(i for i, r in enumerate(printed["robust"]["images"]) if not r["inlier"])
    assert {f"summary:robust/images/{k}/statistic", f"summary:robust/images/{k}/p_value"} <= check_numbers(page)

    assert main(["locate", str(log), "--report", str(tmp_path / "missing" / "r.html")]) != 0  # refused before any work
    captured = capsys.readouterr()
    assert "--report" in captured.err and "does not exist" in captured.err and captured.out == ""


def test_a_wrong_number_is_caught():
    """The checker is not vacuous: a span whose text differs from its block fails it."""
    page = _Page('<span class="num" data-src="s" data-key="a/0" data-fmt=".3f">1.000</span>' * 21
                 + '<script type="application/json" id="s">{"a": [1.0004]}</script>')
    check_numbers(page)
    page.blocks["s"]["a"][0] = 1.0006
    with pytest.raises(AssertionError):
        check_numbers(page)


# --- in the browser ----------------------------------------------------------------------------------------------


def _browser() -> str:
    found = shutil.which("chromium") or shutil.which("chromium-browser")
    if found is None:
        pytest.skip("no chromium on this machine (.ci/run installs Debian's where apt-get can): the page is not rendered")
    return found


def render(page: Path, folder: Path, height: int = 6000) -> tuple[_Page, np.ndarray, list[str]]:
    """Load a copy of `page` (plus the measuring script) in headless chromium: its DOM, a
    screenshot (H, W, 3) in [0, 1] and the console messages."""
    image = pytest.importorskip("matplotlib.image")
    copy = folder / f"shown_{page.name}"
    copy.write_text(page.read_text(encoding="utf-8").replace("</body>", MEASURE), encoding="utf-8")
    shot = folder / f"{page.stem}.png"
    run = subprocess.run([_browser(), "--headless", "--disable-gpu", "--no-sandbox", "--hide-scrollbars",
                          "--force-device-scale-factor=1", f"--window-size=1200,{height}", f"--screenshot={shot}",
                          "--dump-dom", "--enable-logging=stderr", "--v=0", "--no-first-run", "--disable-extensions",
                          f"--user-data-dir={folder / 'profile'}", copy.as_uri()],
                         check=False, capture_output=True, text=True, timeout=60)
    console = [line for line in run.stderr.splitlines() if ":CONSOLE" in line]
    return _Page(run.stdout), image.imread(shot)[:, :, :3], console


def check_rendered(page: _Page, pixels: np.ndarray, console: list[str]) -> None:
    """No console message but the test's own; every figure's plot area holds coloured data."""
    assert any(MARKER in line for line in console), "console messages are not captured"
    assert [line for line in console if MARKER not in line] == []
    boxes = json.loads(page.body["data-boxes"])
    assert boxes["height"] <= pixels.shape[0], "the page is taller than the screenshot"
    assert sorted(b[0] for b in boxes["figures"]) == sorted(page.figures)
    for name, left, top, width, height in boxes["figures"]:
        # inside the axes frame (58 px left, 14 top, 12 right, 42 bottom of every plot), off the frame line
        region = pixels[int(top) + 17:int(top + height) - 45, int(left) + 61:int(left + width) - 15]
        assert region.size and region.std() > 0.02, name
        coloured = np.ptp(region, axis=2) > 0.15  # data are drawn in colour; frame and text in grey
        assert coloured.mean() > 1e-3, name


def test_bundle_report_in_a_browser(bundle_run, tmp_path):
    _browser()
    out, printed = bundle_run
    page, pixels, console = render(out / "report.html", tmp_path)
    check_rendered(page, pixels, console)
    check_bundle_page(page, out, printed)


def test_locate_report_in_a_browser(tmp_path, capsys):
    _browser()
    page_path = tmp_path / "report.html"
    assert main(["locate", str(datasets.data_path("hourmig10.txt")), "--json", "--report", str(page_path)]) == 0
    printed = json.loads(capsys.readouterr().out)
    page, pixels, console = render(page_path, tmp_path, 2400)
    check_rendered(page, pixels, console)
    check_locate_page(page, printed)


def test_a_blank_figure_or_a_console_message_is_caught():
    """The browser checks are not vacuous: a white plot area, or any console message, fails them."""
    page = _Page('<body data-boxes=\'{"height": 400, "figures": [["fig-a", 10, 10, 300, 300]]}\'>'
                 '<figure class="fig" id="fig-a"></figure></body>')
    pixels = np.ones((400, 400, 3))
    console = [f'INFO:CONSOLE:1] "{MARKER}", source: file:///x.html (1)']
    with pytest.raises(AssertionError, match="fig-a"):
        check_rendered(page, pixels, console)
    pixels[100:200, 100:200] = [0.2, 0.4, 0.8]  # data drawn in colour
    check_rendered(page, pixels, console)
    with pytest.raises(AssertionError):
        check_rendered(page, pixels, [*console, 'INFO:CONSOLE:7] "Uncaught TypeError", source: file:///x.html (7)'])
    with pytest.raises(AssertionError, match="not captured"):
        check_rendered(page, pixels, [])


def _synthetic_adjustment(noise_px=(0.2, 0.2, 0.2), points=12, seed=3):
    """A least-squares adjustment of the triplet's RPCs on tie points measured through them with
    the given noise per image (stated sigma 0.2 px)."""
    pytest.importorskip("rasterio")
    from gtsam_mig.geometry.tiepoints import TiePoints
    from gtsam_mig.imagery.rpc_bundle import adjust, build_problem
    from gtsam_mig.io.images import load_images

    images = load_images([TRIPLET / f"img_0{k}.tif" for k in (1, 2, 3)])
    rng = np.random.default_rng(seed)
    centre = images[1].rpc.image_to_ground(np.array([160.0, 160.0]), 200.0)
    offsets = rng.uniform(-5e-4, 5e-4, (points, 2))
    rows = [(f"t{j}", im.image_id, im.rpc.ground_to_image(np.array([centre[0] + dx, centre[1] + dy, 200.0])) + rng.normal(0, s, 2))
            for j, (dx, dy) in enumerate(offsets) for im, s in zip(images, noise_px)]
    setup = build_problem(images, TiePoints.from_rows(*zip(*rows)), pixel_sigma=0.2, assumed_bias_m=4.0, assumed_rand_m=1e-3)
    return adjust(setup, loss=None)


def test_the_variance_components_point_at_the_noisy_image():
    from gtsam_mig.io.report_html import bundle_report

    result = _synthetic_adjustment((0.2, 0.2, 0.5), points=30)
    summary = result.to_dict()
    page = _Page(bundle_report(result, summary))
    components = [d["variance_component"] for d in page.blocks["derived"]["images"]]
    values = [c["value"] for c in components]
    # (0.5 / 0.2)^2 = 6.25 in img_03; through the points it shares, it raises the others' too (this is
    # the first step of Foerstner's estimate, not iterated), but img_03 stands out
    assert values[2] > 3.0 and max(values[:2]) < values[2] / 1.5
    # the images' shares add up to the fit's chi-square and dof, less the bias priors' small share
    chi_square = summary["reference_variance"] * summary["dof"]
    assert 0.98 * chi_square < sum(c["omega"] for c in components) <= chi_square * (1 + 1e-9)
    assert summary["dof"] - 6 <= sum(c["redundancy"] for c in components) <= summary["dof"]
    assert {f"derived:images/{i}/variance_component/{k}" for i in range(3) for k in ("value", "p_value")} <= check_numbers(page)
    assert components[2]["p_value"] < 1e-6 < min(c["p_value"] for c in components[:2])


def test_convergence_angles_and_a_stated_global_test_are_shown_when_the_summary_has_them():
    """Entries other commands may add to summary.json (convergence angles, the global test's
    p-value, per-image figures) are shown from it; without them the page has no such section."""
    from gtsam_mig.io.report_html import bundle_report

    result = _synthetic_adjustment()
    summary = result.to_dict()
    del summary["global_test"]  # as a summary without them (a Python caller's own dict)
    summary.pop("convergence", None)
    for im in summary["images"]:
        im.pop("median_convergence_deg", None)
    plain_text = bundle_report(result, summary)
    plain = _Page(plain_text)
    assert "Convergence angles" not in plain_text and "global_p_value" in plain.blocks["derived"]
    assert "None: every observation is in the final fit" in plain_text  # least squares: nothing rejected
    check_numbers(plain)

    summary["global_test"] = {"statistic": 12.5, "dof": summary["dof"], "p_value": 0.25, "alpha": 0.001, "passed": True}
    summary["convergence_angles_deg"] = [{"images": ["img_01", "img_02"], "median_deg": 9.75}, {"images": ["img_02", "img_03"],
                                                                                                 "median_deg": 11.5}]
    for k, im in enumerate(summary["images"]):
        im["convergence_median_deg"] = 10.0 + k
        im["variance_component"] = 0.5 + k
    text = bundle_report(result, summary)
    page = _Page(text)
    shown = check_numbers(page)
    assert "<h2>Convergence angles</h2>" in text and "global_p_value" not in page.blocks["derived"]
    assert {"summary:global_test/p_value", "summary:convergence_angles_deg/1/median_deg", "summary:images/2/convergence_median_deg",
            "summary:images/1/variance_component"} <= shown


def test_bundle_refuses_a_report_path_that_is_a_folder_before_any_work(tmp_path, capsys):
    (tmp_path / "report.html").mkdir()
    assert main(["bundle", str(tmp_path / "absent.tif"), "--ties", str(tmp_path / "absent.csv"), "--out", str(tmp_path),
                 "--report"]) != 0
    err = capsys.readouterr().err
    assert "--report" in err and "is a folder" in err and "absent" not in err  # the images were not opened
