"""A run's figures drawn on one reused :class:`~canconsensus.report.plots.Sheet` are, byte
for byte, the figures a new matplotlib figure draws, whatever was drawn on it before."""

from __future__ import annotations

from pathlib import Path

import pytest

from canconsensus.api import reference
from canconsensus.consensus.trajectory import Trajectory

plots = pytest.importorskip("canconsensus.report.plots")

BITS = {"SYNC": [47.0, 47.0, 94.0, 47.0], "STATE": [130.0, 0.0, 260.0, 520.0],
        "REFRESH": [0.0, 0.0, 1000.0, 0.0]}
BITS_BY_BUS = {"can0": [47.0, 47.0, 1094.0, 47.0], "can1": [130.0, 0.0, 260.0, 520.0]}


@pytest.fixture(scope="module")
def traj() -> Trajectory:
    return reference("paper", duration_s=3.0).trajectory


class NewFigures(plots.Sheet):
    """A sheet that is a new matplotlib figure for each PNG, as before sheets."""

    def axes(self) -> object:
        self.close()  # the last PNG is written: a new figure and axes
        return super().axes()


def _on_new_figures(traj: Trajectory, out: Path) -> None:
    for folder in (out, out / "one bus", out / "two buses"):
        folder.mkdir()
    with NewFigures() as sheet:
        plots.plot_trajectory(traj, out, "(paper)", sheet=sheet)
        plots.plot_bus_traffic(0.1, BITS, 500_000, out / "one bus", sheet=sheet)
        plots.plot_bus_traffic(0.1, BITS, 500_000, out / "two buses", BITS_BY_BUS,
                               sheet=sheet)


@pytest.mark.slow
def test_every_figure_on_a_used_sheet_is_the_new_figures_byte_for_byte(
    traj: Trajectory, tmp_path: Path
) -> None:
    new = tmp_path / "new"
    _on_new_figures(traj, new)
    names = list(plots.TRAJECTORY_FIGURES)
    for order in (names, names[::-1]):  # after a legend and after none, each way
        used = tmp_path / f"used {order[0]}"
        for folder in (used, used / "one bus", used / "two buses"):
            folder.mkdir()
        with plots.Sheet() as sheet:
            plots.plot_bus_traffic(0.1, BITS, 500_000, used / "two buses", BITS_BY_BUS,
                                   sheet=sheet)
            plots.plot_trajectory(traj, used, "(paper)", only=order, sheet=sheet)
            plots.plot_bus_traffic(0.1, BITS, 500_000, used / "one bus", sheet=sheet)
        for name in names:
            assert (used / name).read_bytes() == (new / name).read_bytes(), (order[0], name)
        for folder in ("one bus", "two buses"):
            for name in ("bits_per_second.png", "bus_load.png"):
                assert ((used / folder / name).read_bytes()
                        == (new / folder / name).read_bytes()), (order[0], folder, name)


def test_a_sheet_with_nothing_drawn_cannot_be_saved(tmp_path: Path) -> None:
    with plots.Sheet() as sheet, pytest.raises(ValueError, match="nothing drawn"):
        sheet.save(tmp_path / "empty.png")
    assert not list(tmp_path.iterdir())


def test_a_figure_that_sets_no_labels_or_grid_gets_none_from_the_one_before(
    traj: Trajectory, tmp_path: Path
) -> None:
    """A sheet resets what a figure need not set: title, axis labels and grid."""
    def bare(sheet: plots.Sheet, path: Path) -> bytes:
        sheet.axes().plot([0.0, 1.0], [0.0, 2.0])
        return sheet.save(path).read_bytes()

    with NewFigures() as sheet:
        new = bare(sheet, tmp_path / "new.png")
    with plots.Sheet() as sheet:
        plots.plot_trajectory(traj, tmp_path, "(paper)", only=["speeds.png"], sheet=sheet)
        assert bare(sheet, tmp_path / "used.png") == new


@pytest.mark.slow
def test_a_replays_figures_are_the_new_figures_byte_for_byte(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Its four figures, the traffic ones then the measured trajectory's, as the replay
    draws them (in its plot pool's processes) are those of ``plot_replay`` in this
    process, on one sheet and on new figures."""
    from canconsensus.network.traffic import TrafficMeter
    from canconsensus.report.plot_pool import PlotPool
    from canconsensus.studies import replay as replay_module

    meters: list[TrafficMeter] = []
    ask = replay_module._ask_for_figures

    def spy(pool: PlotPool, meter: TrafficMeter, out: Path) -> None:
        meters.append(meter)
        ask(pool, meter, out)

    monkeypatch.setattr(replay_module, "_ask_for_figures", spy)
    log = Path(__file__).parent / "data" / "replay" / "paper_0.5s.mcap"
    summary = replay_module.replay(log, out_dir=tmp_path / "pool")
    names = ["bits_per_second.png", "bus_load.png", "position_errors.png", "speeds.png"]
    assert [Path(p).name for p in summary["plots"]] == names
    (meter,) = meters
    for folder in ("sheet", "new"):
        (tmp_path / folder).mkdir()
    replay_module.plot_replay(meter, tmp_path / "sheet")
    with NewFigures() as sheet:
        replay_module.plot_replay(meter, tmp_path / "new", sheet=sheet)
    for name in names:
        want = (tmp_path / "new" / name).read_bytes()
        assert (tmp_path / "pool" / name).read_bytes() == want, name
        assert (tmp_path / "sheet" / name).read_bytes() == want, name
