"""The suite's tiers (tests/conftest.py, docs/testing.md): `--tier quick` and `--tier rest`
together collect every test exactly once, and a module's tier follows from where it lives."""
from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

PROJECT = Path(__file__).resolve().parents[1]


def collected(tier: str) -> tuple[list[str], int]:
    """The test ids of ``tier`` and the number of tests in the whole suite (from pytest's
    closing line, ``N/TOTAL tests collected (M deselected)``)."""
    done = subprocess.run([sys.executable, "-m", "pytest", "--collect-only", "-q", "--tier", tier],
                          cwd=PROJECT, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-2000:]
    closing = re.search(r"(\d+)/(\d+) tests collected", done.stdout)
    assert closing, done.stdout[-500:]
    return [line for line in done.stdout.splitlines() if "::" in line], int(closing.group(2))


def test_the_quick_tier_and_the_rest_are_the_whole_suite_once():
    (quick, total), (rest, total_again) = collected("quick"), collected("rest")
    assert quick and rest and total == total_again
    assert not set(quick) & set(rest)
    assert len(quick) + len(rest) == total
    quick_modules = {test.split("::")[0] for test in quick}
    rest_modules = {test.split("::")[0] for test in rest}
    # The core and the shared-server service modules are quick; servers of their own and other folders are not.
    assert "tests/test_test_tiers.py" in quick_modules and "tests/service/test_service_client.py" in quick_modules
    assert {"tests/service/test_startup.py", "tests/service/test_heavy_work.py"} <= rest_modules
    assert any(module.startswith("tests/browser/") for module in rest_modules)
    assert not any(module.startswith(("tests/browser/", "tests/clients/", "tests/fleet/")) for module in quick_modules)
