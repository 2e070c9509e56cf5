"""The ``guest`` fixture: run commands in the QEMU guest that has SocketCAN ``vcan0``.

Host-side tests in this folder boot the guest through :mod:`tests.vcan.harness`. They skip
only when QEMU cannot be installed (the reason carries apt-get's error), and when they are
themselves running inside the guest, which cannot boot another one. The tests in
``guest/`` need a real ``vcan0`` and are collected only where one exists (in the guest, or
on a Linux host that has it).
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Mapping, Sequence
from pathlib import Path

import pytest

from tests.vcan.harness import (
    REPO_ROOT,
    GuestImage,
    GuestResult,
    GuestUnavailableError,
    ensure_image,
    in_guest,
    run_in_guest,
)

#: Where the kernel exposes the interface the guest-side tests need.
VCAN0 = Path("/sys/class/net/vcan0")

collect_ignore = [] if VCAN0.exists() else ["guest"]


@dataclasses.dataclass
class Guest:
    """Boots a fresh guest per :meth:`run`; see :func:`tests.vcan.harness.run_in_guest`."""

    #: The kernel and initramfs every run boots.
    image: GuestImage
    #: Every result so far, in order (e.g. to report boot times).
    results: list[GuestResult] = dataclasses.field(default_factory=list)

    def run(
        self,
        argv: Sequence[str],
        *,
        timeout_s: float = 300,
        cwd: str | os.PathLike[str] = REPO_ROOT,
        env: Mapping[str, str] | None = None,
    ) -> GuestResult:
        """Run ``argv`` in a new guest in ``cwd`` (default: the repo) and return its result."""
        result = run_in_guest(argv, timeout_s=timeout_s, cwd=cwd, env=env)
        self.results.append(result)
        return result


@pytest.fixture(scope="session")
def guest() -> Guest:
    """A :class:`Guest` whose image is built; skips when QEMU cannot be installed."""
    if in_guest():
        pytest.skip("running inside the vcan guest: host-side tests do not boot another guest")
    try:
        image = ensure_image()
    except GuestUnavailableError as error:
        pytest.skip(f"the QEMU vcan guest is unavailable: {error}")
    return Guest(image=image)
