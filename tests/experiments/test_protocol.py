"""The reproduction protocol (``stigmarl.experiments.protocol``): its settings are checked."""

from __future__ import annotations

import pytest

from stigmarl.config import ConfigError
from stigmarl.experiments import resolve_protocol


@pytest.mark.parametrize("override,key", [('learned=["hybrid","hybrid"]', "learned"),
                                          ('rules=["random","random"]', "rules"),
                                          ("dropouts=3", "dropouts"),
                                          ('dropouts=["a"]', "dropouts"),
                                          ('learned="hybrid"', "learned")])  # fmt: skip
def test_protocol_lists_are_checked(override, key):
    with pytest.raises(ConfigError, match=f"^{key}:"):
        resolve_protocol("smoke", overrides=[override])
