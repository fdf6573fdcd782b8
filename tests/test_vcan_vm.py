"""tools/vcan_vm.sh, the user-mode Linux guest that gives a machine without SocketCAN a real
kernel's vcan0: its exit codes, its output, and that nothing of it outlives it."""

from __future__ import annotations

import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
HARNESS = ROOT / "tools" / "vcan_vm.sh"


def harness(*args: str, timeout: float) -> subprocess.CompletedProcess[str]:
    # capture_output reads to EOF: a process the script left behind with its stdout open
    # would hold this call until the timeout
    return subprocess.run([str(HARNESS), *args], capture_output=True, text=True, cwd=ROOT,
                          timeout=timeout, check=False)


def test_no_command_is_a_usage_error() -> None:
    proc = harness(timeout=30)
    assert proc.returncode == 2
    assert proc.stderr == "vcan_vm: no command given (see --help)\n"
    proc = harness("--timeout", "soon", "true", timeout=30)
    assert proc.returncode == 2
    assert "--timeout takes whole seconds, not 'soon'" in proc.stderr
    proc = harness("--timeout", timeout=30)
    assert proc.returncode == 2
    assert proc.stderr == "vcan_vm: --timeout needs seconds\n"


@pytest.mark.slow
def test_the_command_runs_on_vcan0_and_its_exit_code_and_output_come_back() -> None:
    """The watchdog of --timeout 300 must not keep the caller's pipe open after the guest
    is gone: the call returns in the guest's time, not the watchdog's."""
    proc = harness("--timeout", "300", "sh", "-c",
                   "ip -o link show vcan0 && ip -o link show vcan1 && echo on-the-guest; exit 7",
                   timeout=240)
    if proc.returncode == 3:
        pytest.skip(f"no user-mode Linux guest here: {proc.stderr.strip()}")
    assert proc.returncode == 7, proc.stderr
    assert "vcan0" in proc.stdout
    assert "vcan1" in proc.stdout
    assert proc.stdout.rstrip().endswith("on-the-guest")
