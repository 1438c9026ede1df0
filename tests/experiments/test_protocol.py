"""The reproduction protocol (``stigmarl.experiments.protocol``): its settings are checked."""

from __future__ import annotations

import pytest

from stigmarl.config import ConfigError
from stigmarl.experiments import resolve_protocol


@pytest.mark.parametrize(
    "override,key",
    [
        ('learned=["hybrid","hybrid"]', "learned"),
        ('rules=["random","random"]', "rules"),
        ("dropouts=3", "dropouts"),
        ('dropouts=["a"]', "dropouts"),
        ('learned="hybrid"', "learned"),
    ],
)
def test_protocol_lists_are_checked(override, key):
    with pytest.raises(ConfigError, match=f"^{key}:"):
        resolve_protocol("smoke", overrides=[override])


# sha256 of the newline-joined job keys: a results folder of an earlier version resumes only
# while these stay (the keys hash "comm" and "dropout" as separate fields, as before Comm)
JOB_KEYS_SHA256 = {
    "smoke": "2423f8181853833c7f8b8d25a4a2096db1ff49c221b5e2dd9a1a36ed2ace2d76",
    "quick": "513cfae54d24ae031beff59bf5b20875a7a39b2dacc25dc5820d0400cb131bda",
    "paper": "6636c37881c5339c3615a2540260372ed1b20d2fe39eaf9bda823f8292379523",
}


@pytest.mark.parametrize("preset", sorted(JOB_KEYS_SHA256))
def test_job_keys_are_those_of_earlier_versions(preset):
    import hashlib

    from stigmarl.experiments.protocol import build_jobs
    from stigmarl.sim.comm import Comm

    jobs = build_jobs(*resolve_protocol(preset))
    keys = "\n".join(j.key for j in jobs).encode()
    assert hashlib.sha256(keys).hexdigest() == JOB_KEYS_SHA256[preset]
    local = next(j for j in jobs if j.comm.local)
    assert local.comm == Comm("local", 0.0) and local.label == "eval hybrid seed 0 local 0"
    assert (local.spec["comm"], local.spec["dropout"]) == ("local", 0.0)
    assert {j.comm for j in jobs if j.kind == "train"} == {Comm()}
