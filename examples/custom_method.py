"""A new rule-based method, defined only in this file, evaluated on the paper protocol.

"Victim scent": each drone moves to the neighbouring cell with the strongest victim pheromone
on its map; where no neighbour holds any, it moves to the least-covered neighbour (coverage
pheromone); ties go to the first of N, S, W, E after a uniform random start, and a drone
with no valid move hovers. One policy draw per drone per step.

Run it (``--maps 30 --seeds 5`` is the paper protocol; the defaults are quicker)::

    .venv/bin/python examples/custom_method.py --out runs/victim-scent
    .venv/bin/python examples/custom_method.py --preset paper --maps 30 --seeds 5 --out DIR

It writes ``DIR/episodes.csv`` (its ``method`` column says ``victim_scent``) and prints the
method's mean coverage and victims found beside the random walk's on the same maps.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

import stigmarl
from stigmarl.evaluation import evaluate
from stigmarl.methods import Method, get_method, method_names, register_method
from stigmarl.policies.memory import decision_kernel
from stigmarl.sim.maps import OBSTACLE
from stigmarl.sim.params import COVERAGE, VICTIM
from stigmarl.sim.pcg64 import next_double
from stigmarl.sim.state import current_fields

_DR = (-1, 1, 0, 0)  # N, S, W, E
_DC = (0, 0, -1, 1)


@decision_kernel
def victim_scent_decide(ctx, actions):
    """Strongest victim pheromone among the valid neighbours, else the least covered."""
    st = ctx.state  # the episode State (positions, cell kinds, fields, ...)
    p = ctx.params  # the named KernelParams
    mem = ctx.memory  # this method's Memory: the policy stream is mem.rng
    fields = current_fields(st)
    h, w = st.kinds.shape
    for i in range(st.pos.shape[0]):
        m = i if p.local else 0
        first = min(int(next_double(mem.rng) * 4.0), 3)  # where the tie-break scan starts
        best = 4  # HOVER
        best_victim = 0.0
        best_cover = 0.0
        for k in range(4):
            d = (first + k) % 4
            r = st.pos[i, 0] + _DR[d]
            c = st.pos[i, 1] + _DC[d]
            if r < 0 or r >= h or c < 0 or c >= w or st.kinds[r, c] == OBSTACLE:
                continue
            victim = fields[m, VICTIM, r, c]
            cover = fields[m, COVERAGE, r, c]
            if (
                best == 4
                or victim > best_victim
                or (victim == best_victim and best_victim == 0.0 and cover < best_cover)
            ):
                best, best_victim, best_cover = d, victim, cover
        actions[i] = best


VICTIM_SCENT = Method(
    name="victim_scent",
    kind="rule",
    decide=victim_scent_decide,
    label="Victim scent",
    colour="#e377c2",
    description="strongest victim pheromone, else the least-covered neighbour",
)


def register() -> Method:
    """Register the method (once per process) and return its row."""
    if VICTIM_SCENT.name not in method_names():
        register_method(VICTIM_SCENT)
    return get_method(VICTIM_SCENT.name)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="smoke", help="config preset (paper: the paper's)")
    ap.add_argument("--maps", type=int, default=5, help="evaluation maps (paper: 30)")
    ap.add_argument("--seeds", type=int, default=2, help="policy seeds (paper: 5)")
    ap.add_argument("--out", type=Path, required=True, help="folder for episodes.csv")
    args = ap.parse_args(argv)
    register()
    config = stigmarl.preset(args.preset)
    seeds = range(args.seeds)
    ours = evaluate("victim_scent", config, maps=args.maps, seeds=seeds)
    ours.save(args.out)
    base = evaluate("random", config, maps=args.maps, seeds=seeds)
    for name, res in (("victim_scent", ours), ("random", base)):
        cov = np.mean([r["coverage_pct"] for r in res.records])
        vic = np.mean([r["victims_pct"] for r in res.records])
        print(f"{name:>13}: coverage {cov:6.2f} %  victims {vic:6.2f} %  ({len(res.records)} runs)")
    print(f"wrote {args.out / 'episodes.csv'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
