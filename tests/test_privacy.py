"""Differential privacy (shared/federation/privacy.py, server/privacy.py, client/privacy.py): the
accountant's ε against dp-accounting's own computation, the budget's stop, a ledger resumed from its
state, the sites' clipping and noise on the packed model (its int64 counters untouched), the
server's noise and its refusal of an unclipped update, the settings that do not compose, and the
Flower code these wrap, pinned."""

from __future__ import annotations

import hashlib
import importlib
import inspect
import json

import numpy as np
import pytest
from dp_accounting import dp_event
from dp_accounting.rdp import RdpAccountant as GoogleRdp
from flwr.app import Array, ArrayRecord, ConfigRecord, Context, Message, MessageType, MetricRecord, RecordDict
from flwr.serverapp.exception import PrivacyBudgetExhausted
from hypothesis import given, settings
from hypothesis import strategies as st

from client.privacy import privacy_mod
from server.privacy import PrivacyLedger, add_noise, unclipped, update_norm
from shared.base.errors import UserError
from shared.federation.file import load_federation
from shared.federation.privacy import Privacy

DELTA = 1e-5


@pytest.fixture(autouse=True, scope="module")
def in_a_run():
    """Flower builds messages for the task of the current process: pretend to be a ClientApp's."""
    from flwr.supercore.task_identity import TaskIdentity

    saved = {name: getattr(TaskIdentity, name) for name in ("_run_id", "_task_id", "_node_id")}
    for name in saved:
        setattr(TaskIdentity, name, 1)
    yield
    for name, value in saved.items():
        setattr(TaskIdentity, name, value)


def google_epsilons(z: float, rounds: int, delta: float = DELTA) -> list[float]:
    """ε after each of `rounds` Gaussian mechanisms of multiplier z, as dp-accounting computes it."""
    acc, out = GoogleRdp(), []
    for _ in range(rounds):
        acc.compose(dp_event.GaussianDpEvent(z))
        out.append(acc.get_epsilon(delta))
    return out


@pytest.mark.parametrize("z", [0.5, 1.0, 2.0])
@pytest.mark.parametrize("mode", ["central", "local"])
def test_the_ledgers_epsilon_is_dp_accountings_own(z, mode):
    ledger = PrivacyLedger(Privacy(mode, z, 1.0, DELTA), sites=4)
    ours = [ledger.release(accepted=4 if r != 2 else 3)["epsilon"] for r in range(6)]  # a round with a site gone
    assert ours == pytest.approx(google_epsilons(z, 6), rel=1e-12)
    assert all(a < b for a, b in zip(ours, ours[1:]))  # composition only ever spends
    assert ledger.epsilon() == pytest.approx(ours[-1], rel=1e-12)


def test_the_budget_stops_before_the_round_that_would_pass_it():
    eps = google_epsilons(1.0, 3)
    ledger = PrivacyLedger(Privacy("central", 1.0, 1.0, DELTA, target_epsilon=(eps[1] + eps[2]) / 2), sites=2)
    for r in (1, 2):
        ledger.check_next(r)
        ledger.release(2)
    with pytest.raises(PrivacyBudgetExhausted, match="round 3 would take ε past dp_target_epsilon"):
        ledger.check_next(3)
    assert ledger.accountant.num_releases == 2  # the check spends nothing


def test_a_ledger_restored_from_its_saved_state_goes_on_identically():
    privacy = Privacy("central", 0.8, 2.0, DELTA)
    whole = PrivacyLedger(privacy, sites=4)
    straight = [whole.release(4)["epsilon"] for _ in range(5)]
    first = PrivacyLedger(privacy, sites=4)
    resumed = [first.release(4)["epsilon"] for _ in range(2)]
    state = json.loads(json.dumps(first.state()))  # as the checkpoint's sidecar holds it
    second = PrivacyLedger(privacy, sites=4, state=state)
    resumed += [second.release(4)["epsilon"] for _ in range(3)]
    assert resumed == straight
    with pytest.raises(ValueError):  # another run's accountant is not taken for this one's
        PrivacyLedger(Privacy("central", 0.8, 2.0, 1e-6), sites=4, state=state)


def test_without_noise_nothing_is_accounted_and_epsilon_is_unbounded():
    ledger = PrivacyLedger(Privacy("central", 0.0, 1.0, DELTA), sites=2)
    assert ledger.release(2)["epsilon"] is None and ledger.epsilon() is None
    ledger.check_next(2)  # no target without noise (the federation file refuses one)


def _model(rng, n=400):
    """A packed model as the sites get it: float32 weights and int64 BatchNorm counters."""
    return {"float32": rng.normal(0, 1, n).astype(np.float32), "int64": np.array([5, 5, 5], dtype=np.int64)}


def _round(privacy: Privacy, start: dict, sent: dict) -> dict:
    """The site's reply to a round that starts from `start`, as `privacy_mod` lets it out."""
    config = {"dp": privacy.mode, "dp-noise-multiplier": privacy.noise_multiplier,
              "dp-clip-norm": privacy.clip_norm, "dp-delta": privacy.delta, "preset": "tiny"}  # fmt: skip
    content = RecordDict(
        {"arrays": ArrayRecord({k: Array(v.copy()) for k, v in start.items()}), "config": ConfigRecord(config)}
    )
    msg = Message(content=content, dst_node_id=1, message_type=MessageType.TRAIN)
    seen = {}

    def train(m: Message, _ctx: Context) -> Message:
        seen.update({k: a.numpy().copy() for k, a in m.content["arrays"].items()})  # the whole model, as without DP
        reply = RecordDict({"arrays": ArrayRecord({k: Array(v) for k, v in sent.items()}),
                            "metrics": MetricRecord({"num-examples": 8})})  # fmt: skip
        return Message(content=reply, reply_to=m)

    out = privacy_mod(msg, Context(1, 1, {}, RecordDict(), {}), train)
    assert set(seen) == set(start) and msg.content is content
    assert list(out.content["arrays"].keys()) == list(sent) and out.content["metrics"]["num-examples"] == 8
    return {k: a.numpy() for k, a in out.content["arrays"].items()}


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**31), scale=st.floats(1e-3, 1e3), clip=st.floats(1e-2, 1e2))
def test_central_clipping_bounds_every_sites_update_and_leaves_the_counters(seed, scale, clip):
    rng = np.random.default_rng(seed)
    start = _model(rng)
    step = rng.normal(0, 1, 400).astype(np.float32)
    sent = {"float32": start["float32"] + np.float32(scale / np.linalg.norm(step)) * step, "int64": start["int64"] + 7}
    out = _round(Privacy("central", 1.0, clip, DELTA), start, sent)
    norm = update_norm(start, out)
    assert norm <= clip * (1 + 1e-3) + 1e-5 and unclipped(Privacy("central", 1.0, clip), start, out) is None
    assert np.array_equal(out["int64"], start["int64"] + 7)  # counted steps travel as they are
    if update_norm(start, sent) <= clip:  # already within the norm: sent as it was
        assert np.allclose(out["float32"], sent["float32"], rtol=0, atol=1e-5)
    else:  # the direction kept, the length cut to the clip norm
        change = out["float32"].astype(np.float64) - start["float32"]
        assert norm == pytest.approx(clip, rel=1e-3)
        assert np.dot(change, step) / (np.linalg.norm(change) * np.linalg.norm(step)) > 0.999


def test_local_dp_noises_the_clipped_update_with_std_z_times_c():
    rng = np.random.default_rng(0)
    start = _model(rng, n=200_000)
    sent = {"float32": start["float32"] + np.float32(1e-6), "int64": start["int64"] + 1}  # norm 0.45 < C
    np.random.seed(1)  # Flower's noise draws from numpy's global generator
    out = _round(Privacy("local", 0.5, 2.0, DELTA), start, sent)
    noise = out["float32"].astype(np.float64) - sent["float32"]
    assert np.std(noise) == pytest.approx(0.5 * 2.0, rel=0.01) and abs(np.mean(noise)) < 0.01
    assert np.array_equal(out["int64"], start["int64"] + 1)


def test_the_servers_noise_is_z_c_over_n_on_the_floats_only_and_an_unclipped_update_is_refused():
    privacy = Privacy("central", 2.0, 3.0, DELTA)
    mean = {"float32": np.zeros(200_000, np.float32), "int64": np.array([4], np.int64)}
    np.random.seed(2)
    assert add_noise(privacy, mean, sites=4) == pytest.approx(1.5)
    assert np.std(mean["float32"]) == pytest.approx(1.5, rel=0.01) and mean["int64"][0] == 4
    start = {"float32": np.zeros(3, np.float32), "int64": np.array([0], np.int64)}
    far = {"float32": np.array([3.0, 4.0, 0.0], np.float32), "int64": np.array([9], np.int64)}  # norm 5 > 3
    assert "exceeds dp_clip_norm 3: the site did not clip" in unclipped(privacy, start, far)


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        ('dp = "central"\ndp_noise_multiplier = 1.0\ndp_clip_norm = 1.0\naggregation = "median"',
         "calibrates its noise to the mean"),
        ('dp = "central"\ndp_noise_multiplier = 1.0\ndp_clip_norm = 1.0\nsecure_aggregation = true',
         "do not compose here"),
        ('dp = "local"\ndp_clip_norm = 1.0', "needs dp_noise_multiplier > 0"),
        ('dp = "central"\ndp_noise_multiplier = 1.0', "needs dp_clip_norm > 0"),
        ('dp = "central"\ndp_clip_norm = 1.0\ndp_target_epsilon = 5.0', "without noise ε is unbounded"),
        ('dp = "on"', "dp must be one of off, central, local"),
    ],
)  # fmt: skip
def test_settings_that_do_not_compose_are_refused_with_one_line(tmp_path, extra, message):
    path = tmp_path / "f.toml"
    path.write_text(
        f'preset = "tiny"\nrounds = 2\nclients = 2\nmin_clients = 2\nround_timeout = 60\neval_every = 0\n{extra}\n'
    )
    with pytest.raises(UserError, match=message) as caught:
        load_federation(path)
    assert "\n" not in str(caught.value)


def test_a_federation_files_dp_keys_round_trip(tmp_path):
    from shared.federation.file import save_federation
    from shared.federation.settings import RunSettings

    path = tmp_path / "f.toml"
    path.write_text('preset = "tiny"\nrounds = 3\nclients = 2\nmin_clients = 2\nround_timeout = 60\neval_every = 0\n'
                    'dp = "local"\ndp_noise_multiplier = 0.7\ndp_clip_norm = 2.5\ndp_target_epsilon = 30.0\n')  # fmt: skip
    fed = load_federation(path)
    assert fed.privacy == Privacy("local", 0.7, 2.5, 1e-5, 30.0)
    assert load_federation(save_federation(fed, tmp_path / "again.toml")).privacy == fed.privacy
    run = RunSettings.of(fed, eval_data=(), views=1, seed=0, vit_weights="")
    assert RunSettings.from_config(run.to_config()).privacy() == fed.privacy


def test_flowers_own_mod_cannot_clip_the_packed_model_as_it_is():
    """Why client/privacy.py hands Flower's mods the floating-point arrays only: on the packed model
    with its int64 counters, `fixedclipping_mod` fails (when Flower changes this, the wrap can go)."""
    from flwr.clientapp.mod import fixedclipping_mod
    from flwr.supercore.differential_privacy import KEY_CLIPPING_NORM

    rng = np.random.default_rng(0)
    start = _model(rng)
    content = RecordDict({"arrays": ArrayRecord({k: Array(v) for k, v in start.items()}),
                          "config": ConfigRecord({KEY_CLIPPING_NORM: 0.01})})  # fmt: skip
    msg = Message(content=content, dst_node_id=1, message_type=MessageType.TRAIN)
    sent = {"float32": start["float32"] + 1, "int64": start["int64"] + 1}

    def train(m, _ctx):
        return Message(content=RecordDict({"arrays": ArrayRecord({k: Array(v) for k, v in sent.items()})}), reply_to=m)

    with pytest.raises(TypeError):
        fixedclipping_mod(msg, Context(1, 1, {}, RecordDict(), {}), train)


PINNED = {
    "flwr.clientapp.mod.centraldp_mods.fixedclipping_mod": "e626937ffe4cf7c0",
    "flwr.clientapp.mod.localdp_mod.LocalDpMod": "0f95aedf13b57f0c",
    "flwr.supercore.differential_privacy.compute_clip_model_update": "045a788806e463f8",
    "flwr.supercore.differential_privacy.clip_inputs_inplace": "7368808cc53df2cc",
    "flwr.supercore.differential_privacy.add_gaussian_noise_inplace": "d007f6fc4e3381e7",
    "flwr.supercore.differential_privacy.compute_stdv": "0192dcd7bba8e0f5",
    "flwr.supercore.differential_privacy.get_norm": "11286d7221cbab29",
    "flwr.supercore.privacy_accounting.rdp_accountant.RdpAccountant": "aaf647eccebcf05b",
    # what server/privacy.py says its wrappers hard-code (int arrays noised, FedAvg-only accounting, a failed site skips the round)
    "flwr.serverapp.strategy.dp_fixed_clipping.DifferentialPrivacyFixedClippingBase": "667a19eee61c1a10",
}


def test_the_wrapped_flower_code_is_the_pinned_version():
    def source_hash(dotted: str) -> str:
        module, name = dotted.rsplit(".", 1)
        source = inspect.getsource(getattr(importlib.import_module(module), name))
        return hashlib.sha256(source.encode()).hexdigest()[:16]

    assert {k: source_hash(k) for k in PINNED} == PINNED
