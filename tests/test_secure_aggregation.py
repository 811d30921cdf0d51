"""Secure aggregation end to end at tiny through Flower's engine: two sites, SecAgg+,
`secure_aggregation = true`. The server's strategy only ever receives the one unmasked sum (it
refuses to go on otherwise: server/secure.py), and that sum is the mean of what the sites trained,
to SecAgg+'s quantisation."""

import json
import subprocess
import sys

import numpy as np
import pytest
from safetensors.numpy import load_file
from test_federation_e2e import start_clients, stop

from shared.base.errors import UserError
from shared.federation.file import load_federation
from shared.federation.packing import Layout
from shared.federation.transport import spare_loopback_port

BIN = sys.executable.rsplit("/", 1)[0]
QUANTUM = 16 / 2**22  # SecAgg+: [-8, 8] in 2**22 levels


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_secure_aggregation_two_sites_the_server_sees_only_the_sum(tmp_path):
    port = spare_loopback_port()
    fed = tmp_path / "secure.toml"
    fed.write_text(
        'preset = "tiny"\nrounds = 2\nclients = 2\nmin_clients = 2\nround_timeout = 600\neval_every = 0\n'
        "secure_aggregation = true\n"
    )
    run_dir, record = tmp_path / "run", tmp_path / "updates"
    server = subprocess.Popen(
        [f"{BIN}/server", "--federation", str(fed), "--run-dir", str(run_dir), "--port", str(port)],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    clients = start_clients(tmp_path, port, record=record, data_seeds=[0, 1])
    try:
        out, _ = server.communicate(timeout=840)
    finally:
        stop(clients)
    (tmp_path / "server.out").write_text(out)
    assert server.returncode == 0, out[-4000:]
    assert "Secure aggregation completed" in out
    lines = [json.loads(s) for s in (run_dir / "metrics.jsonl").read_text().splitlines()]
    assert [ln["round"] for ln in lines] == [0, 1, 2] and all(ln["secure"] for ln in lines[1:])
    for ln in lines[1:]:
        assert [c["status"] for c in ln["clients"]] == ["accepted", "accepted"]
        assert all(c["metrics"]["secure"] == 1 and c["weight"] == 1 for c in ln["clients"])
    start = load_file(run_dir / "rounds" / "round-0000.safetensors")
    layout = Layout.of(start)  # the replies as recorded: packed (shared.federation.packing)
    for r in (1, 2):
        sent = [layout.unpack(load_file(p)) for p in sorted(record.glob(f"round-{r:04d}-*.safetensors"))]
        got = load_file(run_dir / "rounds" / f"round-{r:04d}.safetensors")
        assert len(sent) == 2
        for key, value in got.items():
            if np.issubdtype(value.dtype, np.floating):
                mean = (sent[0][key].astype(np.float64) + sent[1][key]) / 2
                assert np.abs(value - mean).max() <= 2 * QUANTUM, key
                assert not np.array_equal(value, sent[0][key]) or np.array_equal(sent[0][key], sent[1][key])
            else:
                assert np.array_equal(value, start[key]), key  # integer buffers stay the server's


def test_secure_aggregation_refuses_robust_aggregators(tmp_path):
    path = tmp_path / "f.toml"
    path.write_text(
        'preset="tiny"\nrounds=2\nclients=2\nmin_clients=2\nround_timeout=10\neval_every=1\n'
        'secure_aggregation=true\naggregation="median"\n'
    )
    with pytest.raises(UserError, match="secure_aggregation hides each site's update"):
        load_federation(path)
    path.write_text(
        'preset="tiny"\nrounds=2\nclients=2\nmin_clients=2\nround_timeout=10\neval_every=1\nsecure_aggregation=1\n'
    )
    with pytest.raises(UserError, match="secure_aggregation must be true or false"):
        load_federation(path)


def secure_strategy():
    from server.secure import SecureFedAvg
    from shared.federation.packing import Layout

    state = {"w": np.zeros((2, 3), np.float32), "n": np.zeros((), np.int64)}
    layout = Layout.of(state)
    return SecureFedAvg(layout, layout.pack(state), {"preset": "tiny"}, 0, min_fit_clients=1, min_available_clients=1)


def fit(value: float, loss=0.1, **metrics):
    from flwr.common import Code, FitRes, Status, ndarrays_to_parameters

    sent = {"loss": loss, "num-examples": 4, **metrics}
    return FitRes(Status(Code.OK, ""), ndarrays_to_parameters([np.full(6, value, np.float64)]), 1, sent)


def test_secure_aggregation_strategy_refuses_to_see_two_different_updates():
    from types import SimpleNamespace

    s = secure_strategy()
    a, b = SimpleNamespace(node_id=1), SimpleNamespace(node_id=2)
    params, metrics = s.aggregate_fit(1, [(a, fit(0.5, 0.1)), (b, fit(0.5, 0.3))], [])
    assert metrics["loss"] == pytest.approx(0.2) and s.rounds[1]["secure"]
    packed = s.packed(params)
    assert packed["float32"].dtype == np.float32 and np.allclose(packed["float32"], 0.5)  # cast back from float64
    with pytest.raises(RuntimeError, match="saw 2 different update vectors"):
        s.aggregate_fit(2, [(a, fit(0.5)), (b, fit(0.7))], [])


@pytest.mark.parametrize(
    "value, metrics, why",
    [
        (np.inf, {}, "not finite"),  # a weight factor of 0: SecAgg+'s division makes it inf
        (9.0, {}, "outside the clipping range"),  # a tiny one scales the mean past +-8
        (0.5, {"loss": "0.1"}, "is not one number: str"),
        (0.5, {"steps": b"\x00" * 64}, "is not one number: bytes"),
        (0.5, {"steps": [1.0, 2.0]}, "is not one number: list"),
    ],
)
def test_secure_aggregation_refuses_an_aggregate_it_cannot_trust(value, metrics, why):
    from types import SimpleNamespace

    s = secure_strategy()
    a, b = SimpleNamespace(node_id=1), SimpleNamespace(node_id=2)
    params, _ = s.aggregate_fit(1, [(a, fit(value, **metrics)), (b, fit(value))], [])
    assert params is None  # the workflow keeps the round's old weights
    assert why in s.rounds[1]["refused"] and len(s.rounds[1]["refused"]) <= 200
    assert {c["status"] for c in s.rounds[1]["clients"]} == {"rejected"}
    assert all(len(c["reason"]) <= 200 for c in s.rounds[1]["clients"])


def test_secure_aggregation_a_halted_round_fails_the_run():
    from flwr.common import ndarrays_to_parameters

    s = secure_strategy()
    s.evaluate(0, ndarrays_to_parameters([np.zeros(6, np.float32)]))  # round 0: the initial weights
    with pytest.raises(RuntimeError, match="round 1: secure aggregation halted"):
        s.evaluate(1, ndarrays_to_parameters([np.zeros(6, np.float32)]))


@pytest.mark.parametrize(
    "cap, weight, examples, why",
    [
        (0, 10**6, 4, "its secure weight 1000000 is not 1"),  # uncapped: every site counts once
        (1000, 5000, 4000, "its secure weight 5000 is not 1000"),  # above the cap SecAgg+'s max_weight is
        (1000, 40, 4, "its secure weight 40 is not 4"),  # more than the examples it reports
        (1000, 0, 4, "its secure weight 0 is not 4"),
        (1000, -4, 4, "its secure weight -4 is not 4"),
    ],
)
def test_secure_aggregation_refuses_a_weight_outside_what_the_site_declares(cap, weight, examples, why):
    """A site's FitRes num_examples is its SecAgg+ weight: a site claiming more than min(its
    num-examples, the cap) would own the mean while the aggregate stays inside the clipping range."""
    from types import SimpleNamespace

    from server.secure import SecureFedAvg

    state = {"w": np.zeros((2, 3), np.float32)}
    layout = Layout.of(state)
    s = SecureFedAvg(layout, layout.pack(state), {}, cap, min_fit_clients=1, min_available_clients=1)
    honest, hostile = fit(0.5), fit(0.5, **{"num-examples": examples})
    honest.num_examples, hostile.num_examples = (min(4, cap) if cap else 1), weight
    params, _ = s.aggregate_fit(1, [(SimpleNamespace(node_id=1), honest), (SimpleNamespace(node_id=2), hostile)], [])
    assert params is None and why in s.rounds[1]["refused"], s.rounds[1]
    assert [c["status"] for c in s.rounds[1]["clients"]] == ["rejected", "rejected"]
    hostile.num_examples = min(examples, cap) if cap else 1  # what client/secure.py sends
    params, metrics = s.aggregate_fit(
        2, [(SimpleNamespace(node_id=1), honest), (SimpleNamespace(node_id=2), hostile)], []
    )
    assert params is not None and "refused" not in s.rounds[2]
