"""Figures for print: 300 dpi by default, ``--dpi`` to change it (refused out of range), and a
win matrix per bench condition from that condition's pairs."""

import struct

import numpy as np
import pytest

from ehss_jax.cli import main


def _png_size(path):
    with open(path, "rb") as f:
        head = f.read(24)
    assert head[:8] == b"\x89PNG\r\n\x1a\n"
    return struct.unpack(">II", head[16:24])


def test_default_dpi_is_300_and_dpi_scales_the_raster(tmp_path):
    base = ["simulate", "fig4.16-tv", "--set", "sim.t_final=0.05", "--set", "sim.ts=1e-4"]
    assert main([*base, "--plot", str(tmp_path / "a.png")]) == 0
    assert main([*base, "--plot", str(tmp_path / "b.png"), "--dpi", "100"]) == 0
    (wa, ha), (wb, hb) = _png_size(tmp_path / "a.png"), _png_size(tmp_path / "b.png")
    # bbox_inches="tight" rounds the box per resolution: the sizes scale as 3:1 to a few pixels.
    assert wa / wb == pytest.approx(3.0, rel=0.02) and ha / hb == pytest.approx(3.0, rel=0.02)
    from ehss_jax import plotting

    plotting.set_dpi(300)  # main() set it for this process


@pytest.mark.parametrize("bad", ["10", "5000", "abc"])
def test_bad_dpi_is_refused(capsys, tmp_path, bad):
    capsys.readouterr()
    with pytest.raises(SystemExit) as e:
        main(["simulate", "fig4.16-tv", "--plot", str(tmp_path / "a.png"), "--dpi", bad])
    err = capsys.readouterr().err.strip()
    assert e.value.code == 2 and len(err.splitlines()) == 1 and "--dpi" in err and "50 to 1200" in err, err
    assert not (tmp_path / "a.png").exists()


def test_win_matrix_per_condition_uses_that_conditions_pairs():
    from ehss_jax.bench.report import win_matrix

    S = {"pairs": [{"condition": "x", "a": "p", "b": "q", "p_a_beats_b": 0.9},
                   {"condition": "y", "a": "p", "b": "q", "p_a_beats_b": 0.3}]}
    labels = ["p", "q"]
    assert win_matrix(S, labels, "x")[0, 1] == pytest.approx(0.9) and win_matrix(S, labels, "x")[1, 0] == pytest.approx(0.1)
    assert win_matrix(S, labels, "y")[0, 1] == pytest.approx(0.3)
    assert win_matrix(S, labels)[0, 1] == pytest.approx(0.6)
    assert np.isnan(win_matrix(S, labels)[0, 0])


def test_win_matrix_marks_the_entries_that_saturate():
    """The axis names an entry saturated on that condition, and over the conditions on how many."""
    from ehss_jax.bench.report import win_labels

    S = {"conditions": ["x", "y"],
         "per_condition": {"x": {"p": {"saturated": True}, "q": {"saturated": False}},
                           "y": {"p": {"saturated": False}, "q": {"saturated": False}}}}
    assert win_labels(S, ["p", "q"], "x") == ["p (sat.)", "q"]
    assert win_labels(S, ["p", "q"], "y") == ["p", "q"]
    assert win_labels(S, ["p", "q"]) == ["p (sat. 1/2)", "q"]


def test_front_points_at_one_place_share_one_label():
    """Points of a front that landed on the same result are labelled once, their limits in order."""
    from ehss_jax.bench.report import point_labels

    inf = float("inf")
    fr = [{"limit": 0.3, "value": 1.0, "p95_error": 2e-3}, {"limit": 0.1, "value": 1.0, "p95_error": 2e-3},
          {"limit": 30.0, "value": 5.0, "p95_error": 1e-4}, {"limit": inf, "value": 5.0, "p95_error": 1e-4},
          {"limit": 3.0, "value": 2.0, "p95_error": 1e-3}]
    assert point_labels(fr) == {(1.0, 2.0): "<= 0.1, 0.3", (2.0, 1.0): "<= 3", (5.0, 0.1): "<= 30, unconstrained"}


def test_a_trajectory_plot_is_written_in_the_format_its_name_asks(tmp_path, capsys):
    base = ["simulate", "fig4.16-tv", "--set", "sim.t_final=0.05", "--set", "sim.ts=1e-4"]
    assert main([*base, "--plot", str(tmp_path / "a.svg")]) == 0
    assert main([*base, "--plot", str(tmp_path / "a.pdf")]) == 0
    assert (tmp_path / "a.svg").read_text().lstrip().startswith(("<?xml", "<svg"))
    assert (tmp_path / "a.pdf").read_bytes()[:5] == b"%PDF-"
    capsys.readouterr()
    assert main([*base, "--plot", str(tmp_path / "a.jpg")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and ".png or .svg or .pdf" in err and not (tmp_path / "a.jpg").exists()
