"""The harness itself: what the guest sees, exit status, output, timeout and guards."""

from __future__ import annotations

import json
import os
import shutil
import sys
from pathlib import Path

import pytest

from tests.vcan import harness
from tests.vcan.conftest import Guest

#: Prints what the guest's command sees as JSON, writes a file for the host, exits with 7.
PROBE = r"""
import json, os, sys
mounts = {line.split()[1]: line.split()[2] for line in open("/proc/mounts")}
open(sys.argv[1], "w").write("written in the guest")
print(json.dumps({
    "cwd": os.getcwd(),
    "executable": sys.executable,
    "pythonpath": os.environ.get("PYTHONPATH"),
    "home": os.environ.get("HOME"),
    "extra": os.environ.get("WMR_PROBE_EXTRA"),
    "in_guest": os.environ.get("WMR_VCAN_GUEST"),
    "interfaces": sorted(os.listdir("/sys/class/net")),
    "shm": mounts.get("/dev/shm"),
    "tmpdir": os.environ.get("TMPDIR"),
}))
sys.exit(7)
"""


@pytest.mark.vcan
def test_guest_runs_command_with_host_interpreter_environment_and_exit_status(
    guest: Guest, monkeypatch: pytest.MonkeyPatch
) -> None:
    run_dir = Path(harness.RUNS_DIR)
    run_dir.mkdir(parents=True, exist_ok=True)
    marker = run_dir / f"probe-{os.getpid()}.txt"
    marker.unlink(missing_ok=True)
    monkeypatch.setenv("PYTHONPATH", str(harness.REPO_ROOT))
    try:
        result = guest.run(
            ["python", "-c", PROBE, str(marker)],
            cwd=run_dir,
            timeout_s=240,
            env={"WMR_PROBE_EXTRA": "yes"},
        )
        assert marker.read_text() == "written in the guest"
    finally:
        marker.unlink(missing_ok=True)
    assert result.returncode == 7, result.console
    seen = json.loads(result.output.strip().splitlines()[-1])
    # "python" resolves to this interpreter: its directory comes first on the guest's PATH
    assert Path(seen.pop("executable")).parent == Path(sys.executable).parent
    assert seen == {
        "cwd": str(run_dir),
        "pythonpath": str(harness.REPO_ROOT),
        "home": os.environ.get("HOME", "/root"),
        "extra": "yes",
        "in_guest": "1",
        "interfaces": ["lo", "vcan0"],
        "shm": "tmpfs",
        "tmpdir": "/dev/shm",
    }
    assert result.boot_s > 0


@pytest.mark.vcan
def test_guest_is_killed_when_timeout_expires(guest: Guest) -> None:
    with pytest.raises(harness.GuestTimeoutError) as raised:
        guest.run(["sleep", "600"], timeout_s=3)
    with pytest.raises(ProcessLookupError):
        os.kill(raised.value.pid, 0)


def test_run_in_guest_refuses_to_boot_inside_the_guest(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv(harness.GUEST_ENV_VAR, "1")
    monkeypatch.setattr(harness, "ensure_image", lambda: pytest.fail("tried to build an image"))
    with pytest.raises(harness.NestedGuestError, match="already inside the vcan guest"):
        harness.run_in_guest(["true"])


def test_apt_failure_is_reported_as_guest_unavailable(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(harness, "_dpkg_installed", lambda package: package != "can-utils")
    monkeypatch.setattr(os, "geteuid", lambda: 0)
    failed = harness.subprocess.CompletedProcess(
        ["apt-get"], 100, stdout="", stderr="E: Unable to locate package can-utils"
    )
    monkeypatch.setattr(harness, "_apt_get", lambda *args: failed)
    with pytest.raises(harness.GuestUnavailableError, match="Unable to locate package can-utils"):
        harness.ensure_packages()


@pytest.mark.vcan
def test_changing_the_init_script_rebuilds_the_initramfs(
    guest: Guest, monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    # A private copy of the cache, so the shared image is left alone.
    cache = tmp_path / "cache"
    shutil.copytree(harness.CACHE_DIR / "kernel", cache / "kernel")
    shutil.copyfile(harness.CACHE_DIR / "kernel.json", cache / "kernel.json")
    monkeypatch.setattr(harness, "CACHE_DIR", cache)
    first = harness.ensure_image().initrd
    assert harness.ensure_image().initrd == first
    monkeypatch.setattr(harness, "INIT_SCRIPT", harness.INIT_SCRIPT + "# changed\n")
    second = harness.ensure_image().initrd
    assert second != first
    assert second.exists() and not first.exists()
