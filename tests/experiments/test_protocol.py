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


@pytest.mark.parametrize(
    "override,message",
    [
        # the issue's cases: a bool is not a number
        (
            "eval_seed=true",
            "eval_seed: must be an integer in 0..9,223,372,036,854,775,807, got True",
        ),
        ("dropouts=[true,false]", "dropouts: expected a list of numbers, got [True, False]"),
        ("eval_seed=-1", "eval_seed: must be an integer in 0..9,223,372,036,854,775,807, got -1"),
        (
            "eval_seed=9223372036854775808",
            "eval_seed: must be an integer in 0..9,223,372,036,854,775,807, "
            "got 9223372036854775808",
        ),
        ("seeds=1001", "seeds: must be an integer in 1..1,000, got 1001"),
        ("maps=100001", "maps: must be an integer in 1..100,000, got 100001"),
        ("maps=true", "maps: must be an integer in 1..100,000, got True"),
        ("episodes=10000001", "episodes: must be an integer in 1..10,000,000, got 10000001"),
        ('dropouts="0"', "dropouts: expected a list of numbers, got '0'"),
        ('env_preset=["smoke"]', "env_preset: unknown preset ['smoke']"),
    ],
)
def test_protocol_numbers_are_bounded_and_never_bools(override, message):
    with pytest.raises(ConfigError) as exc:
        resolve_protocol("smoke", overrides=[override])
    assert str(exc.value) == message


ISSUE_GRID = ["height=2000", "width=2000", "n_drones=441", "start_size=21", "exclusion_size=21"]


def test_a_protocol_whose_dropout_sweep_does_not_fit_is_refused():
    with pytest.raises(ConfigError) as exc:
        resolve_protocol("smoke", overrides=ISSUE_GRID)
    assert str(exc.value) == (
        "n_drones: local comm on a 2000 x 2000 grid with 441 drones needs about 169.5 GB "
        "of pheromone maps (limit 8.0 GB)"
    )
    # without the sweep every job runs global comm, which fits (with a Q-table per drone)
    protocol, env, _ = resolve_protocol("smoke", overrides=[*ISSUE_GRID, "dropouts=[]"])
    assert (protocol.dropouts, env.n_drones) == ((), 441)


def test_a_q_table_per_drone_counts_against_the_limit():
    grid = ["height=1000", "width=1000", "n_drones=49", "battery_bins=100", "dropouts=[]"]
    with pytest.raises(ConfigError, match="^n_drones: 49 Q-tables of 6,912,000 states need"):
        resolve_protocol("smoke", overrides=grid)
    resolve_protocol("smoke", overrides=[*grid, "q_sharing=shared"])
    resolve_protocol("smoke", overrides=[*grid, "learned=[]", "dropout_methods=[]"])


@pytest.mark.parametrize("preset", ["smoke", "quick", "paper"])
def test_protocol_presets_and_the_large_env_are_accepted(preset):
    resolve_protocol(preset)
    resolve_protocol(preset, overrides={"env_preset": "large"})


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


def test_training_jobs_train_without_the_fault_models():
    from stigmarl.experiments.protocol import build_jobs

    clean = build_jobs(*resolve_protocol("smoke"))
    faulty = build_jobs(*resolve_protocol("smoke", overrides=["failure_rate=0.01"]))
    train = [j for j in clean if j.kind == "train"]
    assert [j.key for j in train] == [j.key for j in faulty if j.kind == "train"]
    assert all("failure_rate" not in j.spec["env"] for j in faulty if j.kind == "train")
    evals = [j for j in faulty if j.kind == "eval"]
    assert all(j.spec["env"]["failure_rate"] == 0.01 for j in evals)
    assert not {j.key for j in evals} & {j.key for j in clean}


def test_a_method_option_changes_only_the_keys_of_its_readers():
    from stigmarl.experiments.protocol import build_jobs

    base = {
        (j.kind, j.method, j.seed, j.comm): j.key for j in build_jobs(*resolve_protocol("smoke"))
    }
    other = build_jobs(*resolve_protocol("smoke", overrides=["eval_epsilon=0.1"]))
    for j in other:
        same = j.kind == "train" or j.method in ("random", "frontier", "stigmergy")
        assert (base[j.kind, j.method, j.seed, j.comm] == j.key) == same, j.label


def test_a_link_model_applies_to_the_local_comm_runs_only():
    from stigmarl.experiments.protocol import build_jobs

    over = ["link_model=gilbert_elliott", "dropouts=[0.0]"]
    jobs = build_jobs(*resolve_protocol("smoke", overrides=over))
    local = [j for j in jobs if j.kind == "eval" and j.comm.local]
    glob = [j for j in jobs if j.kind == "eval" and not j.comm.local]
    assert local and all(j.spec["env"]["link_model"] == "gilbert_elliott" for j in local)
    assert glob and all("link_model" not in j.spec["env"] for j in glob)
    clean = {j.key for j in build_jobs(*resolve_protocol("smoke", overrides=["dropouts=[0.0]"]))}
    assert {j.key for j in glob} <= clean  # the global runs are SPEC's runs
    with pytest.raises(ConfigError, match="dropouts: read by link_model = 'iid' only"):
        resolve_protocol("smoke", overrides=["link_model=distance"])


def test_delay_and_corruption_apply_to_the_local_comm_runs_only():
    from stigmarl.experiments.protocol import build_jobs

    over = ["comm_delay=2", "comm_delay_jitter=1", "map_corruption=0.05"]
    jobs = build_jobs(*resolve_protocol("smoke", overrides=over))
    local = [j for j in jobs if j.kind == "eval" and j.comm.local]
    glob = [j for j in jobs if j.kind == "eval" and not j.comm.local]
    assert local and all(j.spec["env"]["comm_delay"] == 2 for j in local)
    assert all(j.spec["env"]["map_corruption"] == 0.05 for j in local)
    assert glob and all("comm_delay" not in j.spec["env"] for j in glob)
    clean = {j.key for j in build_jobs(*resolve_protocol("smoke"))}
    assert {j.key for j in glob} <= clean and not {j.key for j in local} & clean
