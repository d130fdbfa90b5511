"""coordinator.analysis.report: figures of the documented size, report.md, the GIF."""

from __future__ import annotations

import re
import shutil
import struct
from pathlib import Path

import matplotlib.image as mpimg
import numpy as np
import pytest
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.patches import Circle
from PIL import Image

from coordinator.analysis.figures import figure_size_px
from coordinator.analysis.report import FIGURES, ReportResult, summary_rows, write_report
from coordinator.analysis.run_figures import (
    GIF_SIZE_IN,
    MAX_GIF_FRAMES,
    draw_formation,
    gif_frames,
)
from coordinator.record.reader import load_run
from protocol.scenario import DiscObstacle, PolygonObstacle, load_scenario
from tests.unit.coordinator.analysis.conftest import STEPS

GIF_DPI = 50  # small frames keep the test fast; the size still has to match


@pytest.fixture(scope="module")
def report(run_dir: Path) -> ReportResult:
    return write_report(run_dir, gif=True, gif_dpi=GIF_DPI)


def _png_size(path: Path) -> tuple[int, int]:
    """(width, height) from the PNG signature and IHDR chunk."""
    head = path.read_bytes()[:24]
    assert head[:8] == b"\x89PNG\r\n\x1a\n" and head[12:16] == b"IHDR", path
    width, height = struct.unpack(">II", head[16:24])
    return width, height


def test_documented_figure_size() -> None:
    assert figure_size_px(100) == (640, 480)
    assert figure_size_px(50) == (320, 240)


def test_every_figure_is_a_png_of_the_documented_size(report: ReportResult,
                                                      run_dir: Path) -> None:
    assert list(report.figures) == list(FIGURES)
    for name, path in report.figures.items():
        assert path == run_dir / f"{name}.png"
        assert _png_size(path) == (640, 480), name
        pixels = mpimg.imread(path)
        assert pixels.shape[:2] == (480, 640)
        assert float(np.std(pixels[..., :3])) > 0.01, f"{name} is blank"


def test_report_md_links_every_figure_and_the_gif(report: ReportResult,
                                                  run_dir: Path) -> None:
    text = report.report_md.read_text()
    links = re.findall(r"!\[[^\]]*\]\(([^)]+)\)", text)
    assert links == [f"{name}.png" for name in FIGURES] + ["run.gif"]
    assert all((run_dir / link).is_file() for link in links)  # relative to report.md
    assert text.startswith("# Run report: paper_ex3_circle_to_triangle")
    assert "| collisions (segments closer than d_min) | 0 |" in text
    assert "| step latency, median / p99 / max | n/a |" in text  # in-memory: not measured
    assert report.paths == [*report.figures.values(), report.report_md, report.gif]


def test_gif_has_subsampled_frames_of_the_documented_size(report: ReportResult) -> None:
    assert report.gif is not None
    with Image.open(report.gif) as gif:
        assert gif.format == "GIF"
        assert gif.size == figure_size_px(GIF_DPI, GIF_SIZE_IN)
        n_frames = int(getattr(gif, "n_frames", 1))  # GifImageFile has it; typeshed's base not
        assert n_frames == len(gif_frames(STEPS + 1)) == STEPS + 1
        first = np.asarray(gif.convert("RGB"))
        gif.seek(n_frames - 1)
        last = np.asarray(gif.convert("RGB"))
    assert np.any(first != last)  # the robots moved
    assert report.gif.stat().st_size < 5_000_000


def test_gif_frames_are_capped_and_keep_the_ends() -> None:
    frames = gif_frames(481)
    assert len(frames) == MAX_GIF_FRAMES and frames[0] == 0 and frames[-1] == 480
    assert frames == sorted(set(frames))
    assert gif_frames(10) == list(range(10)) and gif_frames(0) == []


def test_out_dir_dpi_and_skipped_gaps(run_dir: Path, tmp_path: Path) -> None:
    result = write_report(run_dir, out_dir=tmp_path, dpi=50, compute_gaps=False)
    assert result.gif is None and not (tmp_path / "run.gif").exists()
    assert {p.parent for p in result.paths} == {tmp_path}
    assert all(_png_size(p) == (320, 240) for p in result.figures.values())


def test_incomplete_record_still_reports(run_dir: Path, tmp_path: Path) -> None:
    # A coordinator killed mid-run: no summary.json and a cut-off MCAP.
    data = (run_dir / "run.mcap").read_bytes()
    (tmp_path / "run.mcap").write_bytes(data[: len(data) // 2])
    assert not load_run(tmp_path).complete
    result = write_report(tmp_path, dpi=40, compute_gaps=False)
    text = result.report_md.read_text()
    assert "**The record is incomplete**" in text and "No summary was recorded." in text
    assert all(_png_size(p) == figure_size_px(40) for p in result.figures.values())


def test_draw_formation_with_and_without_obstacles(run_dir: Path) -> None:
    run = load_run(run_dir)
    n = run.scenario.n_robots
    obstacles: list[DiscObstacle | PolygonObstacle] = [
        DiscObstacle(centre_m=[5.0, 5.0], radius_m=0.5, velocity_mps=[0.1, 0.0]),
        PolygonObstacle(vertices_m=[[0.0, 0.0], [1.0, 0.0], [1.0, 1.0]])]
    none: list[DiscObstacle | PolygonObstacle] = []
    for given, extra_patches in ((none, 0), (obstacles, 2)):
        fig = Figure()
        FigureCanvasAgg(fig)
        ax = fig.add_subplot()
        draw_formation(ax, run.scenario, run.p[0], float(run.t[0]), given)
        assert len(ax.patches) == n + extra_patches  # a safety disc per robot
        discs = ax.patches[extra_patches:]
        assert all(isinstance(p, Circle) for p in discs)
        radii = {round(p.get_radius(), 12) for p in discs if isinstance(p, Circle)}
        assert radii == {run.scenario.safety.d_min_m / 2}
        fig.canvas.draw()


def test_report_without_a_recorder_summary_key_is_still_written(run_dir: Path,
                                                                 tmp_path: Path) -> None:
    # summary.json from an older or failed summarize: missing keys read "n/a".
    shutil.copy(run_dir / "run.mcap", tmp_path / "run.mcap")
    (tmp_path / "summary.json").write_text('{"scenario": "x", "exit": "aborted"}\n')
    text = write_report(tmp_path, dpi=40, compute_gaps=False).report_md.read_text()
    assert "| exit | aborted |" in text and "| collisions (segments closer than d_min) | n/a |" \
        in text


def test_robots_that_differ_are_drawn_at_their_own_radius_and_reported_by_their_barrier(
        ) -> None:
    sc = load_scenario(Path(__file__).resolve().parents[4] / "scenarios"
                       / "goal_swap_mixed.toml")
    p, _ = sc.initial_state()
    fig = Figure()
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    draw_formation(ax, sc, p, 0.0, [])
    radii = [round(patch.get_radius(), 12) for patch in ax.patches if isinstance(patch, Circle)]
    assert radii == [0.45, 0.45, 0.2, 0.2, 0.2, 0.2, 0.2, 0.2]
    rows = dict(summary_rows({"collisions": 0, "min_barrier_gap_m": 0.023,
                              "max_input_ratio": 0.99, "fleet": {}, "steps": 3}, goals=True))
    assert rows["collisions (segments inside a pair's barrier distance)"] == "0"
    assert rows["smallest gap to a pair's own barrier distance"] == "0.023 m"
    assert "initial-split gap (by authority), median / p99 / max" in rows
    assert all("|" not in name for name in rows)  # a Markdown table cell
