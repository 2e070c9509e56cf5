"""Run the SocketCAN checks of ``tests/vcan/guest/`` in one QEMU guest and report each.

One boot runs pytest on ``tests/vcan/guest`` inside the guest (to keep within the CI budget);
each guest test then becomes one host test here that passes, fails or skips as it did in the
guest, with the guest's message.
"""

from __future__ import annotations

import ast
import dataclasses
import sys
import tempfile
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest

from tests.vcan.conftest import Guest
from tests.vcan.harness import CACHE_DIR, REPO_ROOT

GUEST_TESTS_DIR = Path(__file__).resolve().parent / "guest"
#: Seconds for booting the guest and running every guest test under software emulation.
GUEST_SUITE_TIMEOUT_S = 960


def _guest_test_names() -> list[str]:
    """Names of the test functions in ``guest/test_*.py``, read without importing them."""
    names = []
    for path in sorted(GUEST_TESTS_DIR.glob("test_*.py")):
        tree = ast.parse(path.read_text(), filename=str(path))
        names += [
            node.name
            for node in tree.body
            if isinstance(node, ast.FunctionDef) and node.name.startswith("test_")
        ]
    return names


@dataclasses.dataclass(frozen=True)
class GuestOutcome:
    """How one guest test (all its parametrisations) ended, from pytest's JUnit XML."""

    outcome: str  # "passed", "failed" or "skipped"
    message: str


def _outcomes(junit_xml: Path) -> dict[str, GuestOutcome]:
    """Worst outcome of each test function in ``junit_xml`` (failed > skipped > passed)."""
    rank = {"passed": 0, "skipped": 1, "failed": 2}
    outcomes: dict[str, GuestOutcome] = {}
    for case in ET.parse(junit_xml).getroot().iter("testcase"):
        name = case.get("name", "").split("[")[0]
        outcome, message = "passed", ""
        for child in case:
            if child.tag in ("failure", "error"):
                outcome, message = "failed", (child.text or child.get("message") or "")
            elif child.tag == "skipped" and outcome != "failed":
                outcome, message = "skipped", child.get("message", "")
        previous = outcomes.get(name)
        if previous is None or rank[outcome] > rank[previous.outcome]:
            outcomes[name] = GuestOutcome(outcome, message)
    return outcomes


@pytest.fixture(scope="module")
def guest_outcomes(guest: Guest) -> dict[str, GuestOutcome]:
    """Run ``pytest tests/vcan/guest`` in one guest; outcome of each test function."""
    CACHE_DIR.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=CACHE_DIR, prefix="guest-junit-") as tmp:
        junit_xml = Path(tmp) / "junit.xml"
        result = guest.run(
            [
                sys.executable,
                "-m",
                "pytest",
                "-p",
                "no:cacheprovider",
                "-q",
                "-rA",
                f"--junitxml={junit_xml}",
                str(GUEST_TESTS_DIR.relative_to(REPO_ROOT)),
            ],
            timeout_s=GUEST_SUITE_TIMEOUT_S,
        )
        if not junit_xml.exists():
            pytest.fail(
                f"pytest in the guest wrote no report (exit {result.returncode}):\n"
                + result.output[-4000:]
            )
        return _outcomes(junit_xml)


@pytest.mark.vcan
@pytest.mark.timeout(GUEST_SUITE_TIMEOUT_S + 60)  # the first test boots the guest
def test_guest_ran_exactly_the_guest_tests(guest_outcomes: dict[str, GuestOutcome]) -> None:
    assert sorted(guest_outcomes) == sorted(_guest_test_names())


@pytest.mark.vcan
@pytest.mark.timeout(GUEST_SUITE_TIMEOUT_S + 60)
@pytest.mark.parametrize("name", _guest_test_names())
def test_socketcan_check_passes_in_guest(
    guest_outcomes: dict[str, GuestOutcome], name: str
) -> None:
    assert name in guest_outcomes, f"the guest did not run {name}"
    result = guest_outcomes[name]
    if result.outcome == "skipped":
        pytest.skip(f"skipped in the guest: {result.message}")
    assert result.outcome == "passed", f"{name} failed in the guest:\n{result.message}"
