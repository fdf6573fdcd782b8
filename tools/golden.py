"""Record the outputs a behaviour-neutral change must not move, to compare byte for byte.

    python tools/golden.py DIR          # record into DIR (removed first)
    diff -r BEFORE AFTER                # after the change, into another DIR

It runs, through the installed ``canconsensus`` command:

* ``run paper`` (trajectory.csv, summary.json, run.log);
* ``run single --reference``;
* ``run paper --bus timed --bitrate 250000 --loss 0.1 --seed 1``;
* ``run paper --corrupt 0.05 --seed 1``;
* a short sweep (results.csv);
* ``replay`` of every log under tests/data/replay (summary.json, or the error line);

and keeps each summary.json with the keys that measure the host rather than the run
(wall times, decode rates, file lists) taken out, in sorted, indented JSON.
"""

from __future__ import annotations

import argparse
import csv
import json
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
#: summary keys that measure the host, not the run
HOST_KEYS = {"wall_time_s", "elapsed_s", "frames_per_second_decoded", "files", "plots",
             "wall_s"}

RUNS: dict[str, list[str]] = {
    "paper": ["run", "paper", "--no-plots", "--log-format", "log"],
    "single_reference": ["run", "single", "--reference", "--no-plots"],
    "paper_timed_loss": ["run", "paper", "--bus", "timed", "--bitrate", "250000", "--loss",
                         "0.1", "--seed", "1", "--no-plots", "--log-format", "log"],
    "paper_corrupt": ["run", "paper", "--corrupt", "0.05", "--seed", "1", "--no-plots",
                      "--log-format", "log"],
}
SWEEP = ["sweep", "paper", "--duration", "2", "--state-bits", "8,12", "--event-triggered",
         "off,on", "--jobs", "2", "--no-plots"]


def _clean(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _clean(v) for k, v in value.items() if k not in HOST_KEYS}
    if isinstance(value, list):
        return [_clean(v) for v in value]
    return value


def _summary(src: Path, dst: Path) -> None:
    data = json.loads(src.read_text("utf-8"))
    dst.write_text(json.dumps(_clean(data), indent=1, sort_keys=True) + "\n", "utf-8")


def _csv(src: Path, dst: Path) -> None:
    """A results table without its host columns."""
    with src.open(newline="", encoding="utf-8") as fh:
        rows = list(csv.reader(fh))
    keep = [i for i, name in enumerate(rows[0]) if name not in HOST_KEYS]
    with dst.open("w", newline="", encoding="utf-8") as fh:
        csv.writer(fh).writerows([[row[i] for i in keep] for row in rows])


def _canconsensus(*args: str, check: bool = True) -> subprocess.CompletedProcess[str]:
    cmd = [sys.executable, "-m", "canconsensus", *args]
    proc = subprocess.run(cmd, capture_output=True, text=True, check=False, cwd=ROOT)
    if check and proc.returncode != 0:
        raise SystemExit(f"golden: {' '.join(args)} failed: {proc.stderr.strip()}")
    return proc


def record(out: Path) -> None:
    if out.exists():
        shutil.rmtree(out)
    work = out / ".work"
    work.mkdir(parents=True)
    for name, args in RUNS.items():
        folder = work / name
        _canconsensus(*args, "--out", str(folder))
        target = out / name
        target.mkdir()
        shutil.copy(folder / "trajectory.csv", target / "trajectory.csv")
        _summary(folder / "summary.json", target / "summary.json")
        if (folder / "run.log").exists():
            shutil.copy(folder / "run.log", target / "run.log")
    _canconsensus(*SWEEP, "--out", str(work / "sweep"))
    (out / "sweep").mkdir()
    _csv(work / "sweep" / "results.csv", out / "sweep" / "results.csv")
    (out / "replay").mkdir()
    for log in sorted((ROOT / "tests" / "data" / "replay").iterdir()):
        if log.suffix not in (".log", ".mcap", ".asc", ".blf"):
            continue
        folder = work / "replay" / log.name
        proc = _canconsensus("replay", str(log), "--no-plots", "--out", str(folder),
                             check=False)
        if proc.returncode != 0:  # a log of bad input: its one line is the output
            (out / "replay" / f"{log.name}.error").write_text(proc.stderr, "utf-8")
            continue
        _summary(folder / "summary.json", out / "replay" / f"{log.name}.json")
    shutil.rmtree(work)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out", type=Path, help="folder to record into (replaced)")
    record(parser.parse_args().out.resolve())


if __name__ == "__main__":
    main()
