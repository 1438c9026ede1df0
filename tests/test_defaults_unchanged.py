"""With every new key at its default, the paper world gives the values it gave before them.

The equivalence tests compare the compiled engine with the plain-Python reference, so a change
made in both would pass them; these pin what a user gets. The values are those of the tree
before the fault and sensing models (``5f73e74``, just before issue 11's first commit),
checked against it when this test was written: each row's first evaluation run as
``episodes.csv`` writes it, and the sha256 of the whole file of two maps (eval seed 0). A
change that moves any of them changes the paper reproduction's numbers: if that is meant, say
so in the README and update them here.
"""

from __future__ import annotations

import hashlib

import pytest

from stigmarl.checkpoints import load_model
from stigmarl.config import EnvConfig
from stigmarl.evaluation import evaluate
from stigmarl.training import TrainConfig, train

PAPER = EnvConfig()


def _csv(result) -> tuple[str, str]:  # noqa: ANN001 - an EvalResult
    """The first run's CSV line and the first 16 hex digits of the whole file's sha256."""
    text = result.csv_text()
    return text.splitlines()[1], hashlib.sha256(text.encode()).hexdigest()[:16]


@pytest.mark.parametrize(
    ("method", "comm", "dropout", "first_run", "digest"),
    [
        (
            "random",
            "global",
            0.0,
            "random,0,0,global,0.0,72.04225352112677,60.0,0,True,500,503,131,-398.65",
            "a45ef9c3a0bceea2",
        ),
        (
            "random",
            "local",
            0.25,
            "random,0,0,local,0.25,72.04225352112677,60.0,0,True,500,503,131,-398.65",
            "a56fb0386ad0e44d",
        ),
        (
            "frontier",
            "global",
            0.0,
            "frontier,0,0,global,0.0,100.0,100.0,0,True,53,1004,28,-616.5999999999997",
            "2c6be47870dc8cb5",
        ),
        (
            "frontier",
            "local",
            0.25,
            "frontier,0,0,local,0.25,100.0,100.0,0,True,55,1808,79,-2321.2000000000003",
            "6b5885fb9dd0745e",
        ),
        (
            "stigmergy",
            "global",
            0.0,
            "stigmergy,0,0,global,0.0,100.0,100.0,0,True,76,446,70,-493.4999999999991",
            "ba0d6d052d9299c8",
        ),
        (
            "stigmergy",
            "local",
            0.25,
            "stigmergy,0,0,local,0.25,100.0,100.0,0,True,84,2273,12,-3581.8000000000065",
            "9b9ae4692f313d5f",
        ),
    ],
)
def test_rule_based_methods_give_the_values_of_before(method, comm, dropout, first_run, digest):
    assert _csv(evaluate(method, PAPER, maps=2, comm=comm, dropout=dropout)) == (
        first_run,
        digest,
    )


def test_a_trained_hybrid_gives_the_tables_and_values_of_before(tmp_path):
    train("hybrid", 0, PAPER, TrainConfig(episodes=20), tmp_path / "hybrid")
    model = load_model(tmp_path / "hybrid")
    assert hashlib.sha256(model.q.tobytes()).hexdigest()[:16] == "6e05c896fa6a3943"
    result = evaluate("hybrid", PAPER, model=model, maps=2, comm="local", dropout=0.25)
    assert _csv(result) == (
        "hybrid,0,0,local,0.25,85.98591549295774,85.0,0,True,500,437,108,-387.5000000000002",
        "9c8397f76707097d",
    )
