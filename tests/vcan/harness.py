"""Run a command in a QEMU guest whose kernel has SocketCAN and a ``vcan0`` interface.

The development and CI kernels have no ``AF_CAN`` and no ``vcan`` module, so the real
SocketCAN path is tested in a throw-away virtual machine:

* the host's Debian kernel image (the one ``linux-image-amd64`` depends on) is downloaded
  once with ``apt-get download`` and its virtio, 9p and CAN modules are kept in
  ``tests/vcan/.cache/``;
* a small busybox initramfs loads those modules, mounts the host's ``/`` over virtio-9p,
  creates ``vcan0`` and runs the command in a ``chroot`` of the host's file system, so the
  guest sees the same interpreter, packages and work tree as the host;
* QEMU runs under software emulation (``-accel tcg``, never KVM), with no network device:
  nothing leaves the host.

The command's exit status is written by the guest into a run directory on the host (seen
through 9p at the same path) and its output is both streamed on the serial console and
saved there.

Run from the command line::

    python tests/vcan/harness.py [--timeout S] -- CMD ...
    python tests/vcan/harness.py --build-only

or from Python with :func:`run_in_guest`.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import fcntl
import gzip
import hashlib
import json
import lzma
import os
import platform
import re
import shlex
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import IO

#: The work tree this harness belongs to (``tests/vcan/harness.py`` → repo root).
REPO_ROOT = Path(__file__).resolve().parents[2]
#: Downloads, the extracted kernel and the initramfs (gitignored).
CACHE_DIR = Path(__file__).resolve().parent / ".cache"
#: Run directories (command script, output, exit status), shared with the guest over 9p.
RUNS_DIR = CACHE_DIR / "runs"
#: The guest's TMPDIR: its own tmpfs, since 9p cannot serve unlinked open files, which
#: ``tempfile.TemporaryFile`` and pytest's capture rely on. The host's /tmp stays visible,
#: so a work tree under /tmp (a CI clone, say) runs in the guest at the same path.
GUEST_TMPDIR = "/dev/shm"

#: Environment variable set to ``"1"`` inside the guest; see :func:`in_guest`.
GUEST_ENV_VAR = "WMR_VCAN_GUEST"

#: Debian package that provides each host tool the harness needs.
HOST_PACKAGES: Mapping[str, str] = {
    "qemu-system-x86": "qemu-system-x86_64",
    "busybox-static": "busybox",
    "cpio": "cpio",
    "can-utils": "candump",
}

#: Kernel modules loaded by the guest's init, in dependency order. A module missing from the
#: kernel package (built in, or merged into another module in that kernel version) is skipped.
GUEST_MODULES: Sequence[str] = (
    "virtio_ring",
    "virtio",
    "virtio_pci_modern_dev",
    "virtio_pci_legacy_dev",
    "virtio_pci",
    "9pnet",
    "9pnet_virtio",
    "netfs",
    "fscache",
    "9p",
    "can",
    "can-raw",
    "can-dev",
    "vcan",
)

#: Meta-package whose dependency names the kernel image to boot.
KERNEL_META_PACKAGE = "linux-image-amd64"

#: Lines the guest's init prints on the serial console around the command.
START_MARKER = "WMR-GUEST-START"
EXIT_MARKER = "WMR-GUEST-EXIT"

#: The guest's /init (busybox ash). ``wmr_run=DIR`` on the kernel command line names the run
#: directory on the host; DIR/cmd.sh is run in the chroot and DIR/rc receives its status.
INIT_SCRIPT = f"""#!/bin/busybox sh
/bin/busybox --install -s /bin
export PATH=/bin
mount -t proc proc /proc
mount -t sysfs sysfs /sys
mount -t devtmpfs devtmpfs /dev
exec </dev/console >/dev/console 2>&1

fail() {{
    echo "wmr-guest: $*"
    echo "{EXIT_MARKER} 125"
    poweroff -f
}}

for module in $(cat /lib/modules/order); do
    insmod "/lib/modules/$module.ko" || fail "insmod $module failed"
done

run=$(sed -n 's/.*wmr_run=\\([^ ]*\\).*/\\1/p' /proc/cmdline)
[ -n "$run" ] || fail "no wmr_run= on the kernel command line"

mkdir -p /host
mount -t 9p -o trans=virtio,version=9p2000.L,msize=512000,cache=loose host /host \\
    || fail "cannot mount the host file system over 9p"
mount --bind /proc /host/proc
mount --bind /sys /host/sys
mount --bind /dev /host/dev
mkdir -p /host/dev/shm
mount -t tmpfs -o mode=1777 shm /host/dev/shm

ip link set lo up
ip link add dev vcan0 type vcan || fail "cannot create vcan0"
ip link set up vcan0

echo "{START_MARKER}"
{{
    chroot /host /bin/sh "$run/cmd.sh"
    echo "$?" > "/host$run/rc"
}} 2>&1 | tee "/host$run/output"
echo "{EXIT_MARKER} $(cat "/host$run/rc")"
sync
poweroff -f
"""


class GuestError(RuntimeError):
    """The guest could not be built, booted or did not report its command's exit status.

    Examples: a kernel module failed to load, the 9p mount failed, the guest powered off
    before writing the exit status.
    """


class GuestUnavailableError(GuestError):
    """QEMU or the guest's kernel cannot be installed on this host (tests skip on this).

    Examples: ``apt-get`` is missing or fails, the host is not x86-64, not running as root.
    """


class GuestTimeoutError(GuestError, TimeoutError):
    """The guest did not finish within the timeout; QEMU was killed."""

    def __init__(self, message: str, pid: int) -> None:
        super().__init__(message)
        #: Process id of the QEMU that was killed.
        self.pid = pid


class NestedGuestError(GuestError):
    """:func:`run_in_guest` was called inside the guest, which cannot boot another one."""


@dataclasses.dataclass(frozen=True)
class GuestImage:
    """A bootable kernel and initramfs in :data:`CACHE_DIR`."""

    #: Path of the kernel image (``vmlinuz``).
    kernel: Path
    #: Path of the gzip-compressed newc initramfs.
    initrd: Path
    #: Kernel release, e.g. ``"6.1.0-50-amd64"``.
    kernel_release: str


@dataclasses.dataclass(frozen=True)
class GuestResult:
    """What a command run in the guest produced."""

    #: The command's exit status inside the guest.
    returncode: int
    #: The command's stdout and stderr, interleaved.
    output: str
    #: Seconds from starting QEMU until the command started in the guest.
    boot_s: float
    #: The whole serial console (kernel, init and command), for diagnostics.
    console: str


def in_guest() -> bool:
    """Return True when this process runs inside the vcan guest."""
    return os.environ.get(GUEST_ENV_VAR) == "1"


def _run(argv: Sequence[str], **kwargs: object) -> subprocess.CompletedProcess[str]:
    return subprocess.run(  # type: ignore[call-overload, no-any-return]
        list(argv), capture_output=True, text=True, check=False, **kwargs
    )


def _tail(text: str, lines: int = 15) -> str:
    return "\n".join(text.strip().splitlines()[-lines:])


def _apt_get(*args: str) -> subprocess.CompletedProcess[str]:
    env = dict(os.environ, DEBIAN_FRONTEND="noninteractive")
    return _run(["apt-get", "-q", *args], env=env)


def _dpkg_installed(package: str) -> bool:
    result = _run(["dpkg-query", "-W", "-f=${Status}", package])
    return result.returncode == 0 and result.stdout.endswith(" installed")


def ensure_packages() -> None:
    """Install the host tools in :data:`HOST_PACKAGES` with apt-get, only those missing.

    Raises
    ------
    GuestUnavailableError
        When the host is not x86-64 Debian run as root, or apt-get fails (its error is in
        the message).
    """
    if platform.machine() != "x86_64":
        raise GuestUnavailableError(
            f"the vcan guest needs an x86-64 host, but this one is {platform.machine()}"
        )
    if shutil.which("dpkg-query") is None or shutil.which("apt-get") is None:
        raise GuestUnavailableError(
            "the vcan guest needs Debian's apt-get to install " + " ".join(HOST_PACKAGES)
        )
    missing = [package for package in HOST_PACKAGES if not _dpkg_installed(package)]
    if not missing:
        return
    if os.geteuid() != 0:
        raise GuestUnavailableError(
            "the vcan guest needs these packages, and installing them needs root: "
            + " ".join(missing)
        )
    result = _apt_get("install", "-y", "--no-install-recommends", *missing)
    if result.returncode != 0:
        _apt_get("update")
        result = _apt_get("install", "-y", "--no-install-recommends", *missing)
    if result.returncode != 0:
        raise GuestUnavailableError(
            f"apt-get install {' '.join(missing)} failed (exit {result.returncode}):\n"
            + _tail(result.stderr or result.stdout)
        )


def _kernel_package_name() -> str:
    """Return the kernel image package that :data:`KERNEL_META_PACKAGE` depends on."""
    for attempt in range(2):
        result = _run(["apt-cache", "depends", KERNEL_META_PACKAGE])
        match = re.search(r"Depends:\s*(linux-image-\S+)", result.stdout)
        if match:
            return match.group(1)
        if attempt == 0:
            _apt_get("update")
    raise GuestUnavailableError(
        f"apt-cache cannot resolve the kernel of {KERNEL_META_PACKAGE}:\n"
        + _tail(result.stderr or result.stdout)
    )


def _module_index(modules_dir: Path) -> dict[str, Path]:
    """Map each module name, with '-' spelled '_' as modprobe does, to its file."""
    index: dict[str, Path] = {}
    for path in sorted(modules_dir.rglob("*.ko*")):
        name, _, compression = path.name.partition(".ko")
        if compression in ("", ".xz", ".zst"):
            index[name.replace("-", "_")] = path
    return index


def _copy_module(source: Path, target: Path) -> None:
    """Copy a kernel module to ``target`` uncompressed (busybox insmod wants plain .ko)."""
    if source.name.endswith(".xz"):
        target.write_bytes(lzma.decompress(source.read_bytes()))
    elif source.name.endswith(".zst"):
        if shutil.which("zstd") is None:
            raise GuestError(f"kernel module {source.name} is zstd-compressed; install zstd")
        with target.open("wb") as out:
            subprocess.run(["zstd", "-dc", str(source)], stdout=out, check=True)
    else:
        shutil.copyfile(source, target)


def _ensure_kernel() -> tuple[Path, Path, str]:
    """Return (vmlinuz, directory of the needed plain .ko files, kernel release).

    The kernel package is downloaded and reduced to what the guest needs once; later calls
    read ``kernel.json`` and ask apt nothing.
    """
    record = CACHE_DIR / "kernel.json"
    if record.exists():
        info = json.loads(record.read_text())
        kernel_dir = CACHE_DIR / "kernel" / info["release"]
        if (kernel_dir / "vmlinuz").exists():
            return kernel_dir / "vmlinuz", kernel_dir / "modules", info["release"]
    package = _kernel_package_name()
    with tempfile.TemporaryDirectory(dir=CACHE_DIR, prefix="kernel-download-") as tmp:
        downloaded = _run(["apt-get", "-q", "download", package], cwd=tmp)
        debs = list(Path(tmp).glob("*.deb"))
        if downloaded.returncode != 0 or len(debs) != 1:
            raise GuestUnavailableError(
                f"apt-get download {package} failed (exit {downloaded.returncode}):\n"
                + _tail(downloaded.stderr or downloaded.stdout)
            )
        extracted = Path(tmp) / "root"
        subprocess.run(["dpkg", "-x", str(debs[0]), str(extracted)], check=True)
        releases = sorted((extracted / "lib" / "modules").iterdir())
        if len(releases) != 1:
            raise GuestError(f"{debs[0].name} holds {len(releases)} kernel releases, not one")
        release = releases[0].name
        kernel_dir = CACHE_DIR / "kernel" / release
        shutil.rmtree(kernel_dir, ignore_errors=True)
        (kernel_dir / "modules").mkdir(parents=True)
        shutil.copyfile(extracted / "boot" / f"vmlinuz-{release}", kernel_dir / "vmlinuz")
        index = _module_index(releases[0] / "kernel")
        for name in GUEST_MODULES:
            source = index.get(name.replace("-", "_"))
            if source is not None:
                _copy_module(source, kernel_dir / "modules" / f"{name}.ko")
    record.write_text(json.dumps({"package": package, "release": release}, indent=2) + "\n")
    return kernel_dir / "vmlinuz", kernel_dir / "modules", release


def _build_initramfs(modules_dir: Path, target: Path) -> None:
    """Write a gzip-compressed newc cpio archive with busybox, the modules and /init."""
    busybox = shutil.which("busybox", path="/bin:/usr/bin:/sbin:/usr/sbin")
    if busybox is None:
        raise GuestError("busybox is not installed (package busybox-static)")
    with tempfile.TemporaryDirectory(dir=CACHE_DIR, prefix="initramfs-") as tmp:
        root = Path(tmp)
        for directory in ("bin", "proc", "sys", "dev", "host", "lib/modules"):
            (root / directory).mkdir(parents=True)
        shutil.copyfile(busybox, root / "bin" / "busybox")
        (root / "bin" / "busybox").chmod(0o755)
        (root / "init").write_text(INIT_SCRIPT)
        (root / "init").chmod(0o755)
        present = [name for name in GUEST_MODULES if (modules_dir / f"{name}.ko").exists()]
        for name in present:
            shutil.copyfile(modules_dir / f"{name}.ko", root / "lib" / "modules" / f"{name}.ko")
        (root / "lib" / "modules" / "order").write_text("\n".join(present) + "\n")
        names = sorted(str(path.relative_to(root)) for path in root.rglob("*"))
        archive = subprocess.run(
            ["cpio", "-o", "-H", "newc", "--quiet", "--owner=0:0"],
            input=("\n".join(names) + "\n").encode(),
            cwd=root,
            capture_output=True,
            check=False,
        )
        if archive.returncode != 0:
            raise GuestError(f"cpio failed: {archive.stderr.decode(errors='replace')}")
        partial = target.with_suffix(".partial")
        partial.write_bytes(gzip.compress(archive.stdout, compresslevel=6))
        partial.replace(target)


@contextlib.contextmanager
def _cache_lock() -> Iterator[None]:
    CACHE_DIR.mkdir(parents=True, exist_ok=True)
    with (CACHE_DIR / ".lock").open("w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        yield


def ensure_image() -> GuestImage:
    """Install the host tools and build the guest's kernel and initramfs, if not cached.

    The initramfs is named after a hash of the init script, the module list and busybox, so
    changing any of them rebuilds it.

    Raises
    ------
    GuestUnavailableError
        When QEMU or the kernel package cannot be installed.
    """
    ensure_packages()
    with _cache_lock():
        kernel, modules_dir, release = _ensure_kernel()
        digest = hashlib.sha256(INIT_SCRIPT.encode())
        digest.update(release.encode())
        for name in GUEST_MODULES:
            module = modules_dir / f"{name}.ko"
            digest.update(f"{name}:{module.exists()}".encode())
        busybox = shutil.which("busybox", path="/bin:/usr/bin:/sbin:/usr/sbin")
        if busybox is not None:
            digest.update(Path(busybox).read_bytes())
        initrd = CACHE_DIR / f"initramfs-{digest.hexdigest()[:16]}.cpio.gz"
        if not initrd.exists():
            for stale in CACHE_DIR.glob("initramfs-*.cpio.gz"):
                stale.unlink()
            _build_initramfs(modules_dir, initrd)
    return GuestImage(kernel=kernel, initrd=initrd, kernel_release=release)


def _guest_environment(extra: Mapping[str, str] | None) -> dict[str, str]:
    """The environment essentials the command gets in the guest (a fresh, small one)."""
    interpreter_dir = str(Path(sys.executable).parent)
    path = os.environ.get("PATH", "/usr/local/bin:/usr/bin:/bin")
    env = {
        "PATH": f"{interpreter_dir}:{path}",
        "HOME": os.environ.get("HOME", "/root"),
        "LANG": "C.UTF-8",
        "TERM": "dumb",
        "PYTHONUNBUFFERED": "1",
        "TMPDIR": GUEST_TMPDIR,
        "WMR_GUEST_PYTHON": sys.executable,
        GUEST_ENV_VAR: "1",
    }
    for name in ("PYTHONPATH", "VIRTUAL_ENV", "CI"):
        if name in os.environ:
            env[name] = os.environ[name]
    env.update(extra or {})
    return env


def _command_script(argv: Sequence[str], cwd: Path, env: Mapping[str, str]) -> str:
    lines = ["#!/bin/sh", f"cd {shlex.quote(str(cwd))} || exit 126"]
    lines += [f"export {name}={shlex.quote(value)}" for name, value in env.items()]
    lines.append(shlex.join(argv))
    return "\n".join(lines) + "\n"


def _qemu_argv(image: GuestImage, run_dir: Path) -> list[str]:
    return [
        "qemu-system-x86_64",
        "-accel", "tcg",  # KVM hangs after "Probing EDD" on these hosts
        "-cpu", "max",  # the default model lacks instructions the host's Python uses
        "-m", "2G",
        "-smp", "2",
        "-nodefaults",
        "-display", "none",
        "-serial", "stdio",
        "-monitor", "none",
        "-nic", "none",
        "-no-reboot",
        "-kernel", str(image.kernel),
        "-initrd", str(image.initrd),
        "-virtfs", "local,path=/,mount_tag=host,security_model=none,id=host,multidevs=remap",
        "-append",
        f"console=ttyS0 quiet loglevel=3 panic=-1 edd=off wmr_run={run_dir}",
    ]  # fmt: skip


def run_in_guest(
    argv: Sequence[str],
    *,
    timeout_s: float = 300,
    cwd: str | os.PathLike[str] = REPO_ROOT,
    env: Mapping[str, str] | None = None,
    stream: IO[str] | None = None,
) -> GuestResult:
    """Boot the guest, run ``argv`` in the host's file system there, and power off.

    The command runs in ``cwd`` with PATH (the directory of ``sys.executable`` first, so
    ``python`` is this interpreter), HOME, PYTHONPATH and VIRTUAL_ENV as here, plus
    ``WMR_VCAN_GUEST=1`` and ``env``. ``vcan0`` and ``lo`` are up; ``/dev/shm`` is the
    guest's own tmpfs and its TMPDIR, everything else is the host's file system.

    Parameters
    ----------
    argv : sequence of str
        The command and its arguments (no shell).
    timeout_s : float
        Seconds for boot plus command; QEMU is killed when they run out.
    cwd : path-like
        Directory the command runs in (a host path, the same in the guest).
    env : mapping of str to str, optional
        Extra environment variables.
    stream : text file, optional
        Where to copy the serial console as it arrives (e.g. ``sys.stdout``).

    Returns
    -------
    GuestResult

    Raises
    ------
    GuestUnavailableError
        When QEMU cannot be installed.
    GuestTimeoutError
        When the guest is still running after ``timeout_s`` seconds.
    GuestError
        When the guest did not report the command's exit status.
    NestedGuestError
        When called inside the guest.
    ValueError
        When ``argv`` is empty.
    """
    if in_guest():
        raise NestedGuestError("already inside the vcan guest: it cannot boot another one")
    if not argv:
        raise ValueError("argv must name a command")
    workdir = Path(cwd).resolve()
    image = ensure_image()
    if any(character.isspace() for character in str(RUNS_DIR)):
        raise GuestError(
            f"the run directory {RUNS_DIR} must not contain whitespace "
            "(it is passed on the kernel command line)"
        )
    RUNS_DIR.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=RUNS_DIR) as tmp:
        run_dir = Path(tmp)
        (run_dir / "cmd.sh").write_text(_command_script(argv, workdir, _guest_environment(env)))
        return _boot(image, run_dir, timeout_s, stream)


def _boot(
    image: GuestImage, run_dir: Path, timeout_s: float, stream: IO[str] | None
) -> GuestResult:
    """Run QEMU on ``run_dir`` (holding cmd.sh) and collect what the guest left there."""
    console: list[str] = []
    started_at: list[float] = []
    start = time.monotonic()
    qemu = subprocess.Popen(
        _qemu_argv(image, run_dir),
        stdin=subprocess.DEVNULL,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        start_new_session=True,
    )
    assert qemu.stdout is not None

    def read_console() -> None:
        assert qemu.stdout is not None
        for raw in qemu.stdout:
            line = raw.decode(errors="replace").replace("\r", "")
            if line.strip() == START_MARKER and not started_at:
                started_at.append(time.monotonic())
            console.append(line)
            if stream is not None:
                stream.write(line)
                stream.flush()

    reader = threading.Thread(target=read_console, daemon=True)
    reader.start()
    try:
        qemu.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        os.kill(qemu.pid, signal.SIGKILL)
        qemu.wait()
        reader.join(timeout=5)
        raise GuestTimeoutError(
            f"the vcan guest did not finish within {timeout_s:g} s; killed QEMU "
            f"(pid {qemu.pid}). Console tail:\n{_tail(''.join(console))}",
            pid=qemu.pid,
        ) from None
    finally:
        if qemu.poll() is None:
            os.kill(qemu.pid, signal.SIGKILL)
            qemu.wait()
    reader.join(timeout=5)
    text = "".join(console)
    rc_file = run_dir / "rc"
    status = rc_file.read_text().strip() if rc_file.exists() else ""
    if not status.lstrip("-").isdigit():
        raise GuestError(
            f"the vcan guest exited (QEMU status {qemu.returncode}) without the command's "
            f"exit status. Console tail:\n{_tail(text)}"
        )
    output_file = run_dir / "output"
    output = output_file.read_text(errors="replace") if output_file.exists() else ""
    boot_s = (started_at[0] if started_at else time.monotonic()) - start
    return GuestResult(returncode=int(status), output=output, boot_s=boot_s, console=text)


def main(argv: Sequence[str] | None = None) -> int:
    """Command line: ``harness.py [--timeout S] -- CMD ...`` or ``harness.py --build-only``."""
    parser = argparse.ArgumentParser(
        description="Run a command in a QEMU guest with SocketCAN vcan0 "
        "(the host's file system, chrooted).",
    )
    parser.add_argument("--timeout", type=float, default=300, help="seconds (default 300)")
    parser.add_argument("--cwd", default=os.getcwd(), help="directory to run in")
    parser.add_argument(
        "--build-only", action="store_true", help="install QEMU and build the image, then exit"
    )
    parser.add_argument("command", nargs=argparse.REMAINDER, help="-- CMD ...")
    args = parser.parse_args(argv)
    command = args.command[1:] if args.command[:1] == ["--"] else args.command
    try:
        if args.build_only:
            image = ensure_image()
            print(f"kernel {image.kernel_release}: {image.kernel}\ninitramfs: {image.initrd}")
            return 0
        if not command:
            parser.error("give a command after --")
        result = run_in_guest(command, timeout_s=args.timeout, cwd=args.cwd, stream=sys.stdout)
    except GuestError as error:
        print(f"harness: {error}", file=sys.stderr)
        return 124 if isinstance(error, GuestTimeoutError) else 125
    print(
        f"harness: guest booted in {result.boot_s:.1f} s; exit status {result.returncode}",
        file=sys.stderr,
    )
    return result.returncode


if __name__ == "__main__":
    sys.exit(main())
