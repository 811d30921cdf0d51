"""`fedgrasp compare`: the pool / pool-fed / fed comparison end to end, with its report
(the same as `fedgrasp study federated`)."""

from __future__ import annotations


def add_parser(sub) -> None:
    from shared.commands import study

    p = sub.add_parser(
        "compare",
        help="train and compare the pool, pool-fed and fed backbones; write report.md (= study federated)",
        description="Render the data, train `pool` locally and run `pool-fed` and `fed` as real federations "
        "(server and client processes on 127.0.0.1), evaluate novel views, train a dGrasp readout on each "
        "frozen backbone, grasp in simulation with the tuned dGrasp policy, and write report.md. "
        "1-view backbones by default, as the thesis.",
    )
    study.add_options(p)
    p.set_defaults(run=run, name="federated")


def run(args) -> int:
    from shared.commands import study

    return study.run(args)
