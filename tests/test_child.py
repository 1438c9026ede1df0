"""A child process ends with the process that started it, whatever that process's id."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

CODE = (
    "import sys; from stigmarl._child import die_with_parent; "
    "die_with_parent(int(sys.argv[1])); print('alive')"
)


@pytest.mark.slow
@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="PR_SET_PDEATHSIG is Linux's")
@pytest.mark.parametrize(("parent", "alive"), [("mine", True), ("another", False)])
def test_a_child_goes_on_only_under_the_parent_that_handed_down_its_id(parent, alive):
    """Its own parent's id (which may be 1 in a container) lets it run; any other id means
    its parent died before the death signal was set, so it exits at once, code 1."""
    pid = os.getpid() if parent == "mine" else os.getpid() + 1
    proc = subprocess.run(
        [sys.executable, "-c", CODE, str(pid)], capture_output=True, text=True, check=False
    )
    assert (proc.returncode, proc.stdout) == ((0, "alive\n") if alive else (1, ""))
