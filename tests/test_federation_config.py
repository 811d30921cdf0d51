"""Federation files and update validation / FedAvg (no Flower processes needed)."""

from pathlib import Path

import numpy as np
import pytest

from server.aggregation import weighted_average
from server.validation import update_problem
from shared.base.errors import UserError
from shared.federation.file import FIELDS, Aggregation, Federation, load_federation, save_federation

FEDERATIONS = Path(__file__).resolve().parents[1] / "deploy" / "federations"


def test_shipped_federations():
    pool_fed = load_federation(FEDERATIONS / "pool-fed.toml")
    assert (pool_fed.clients, pool_fed.sites) == (2, ("pooled", "pooled"))
    fed = load_federation(FEDERATIONS / "fed.toml", rounds=5, preset="small")
    assert fed.clients == 4 and fed.rounds == 5 and fed.preset == "small"
    assert set(fed.sites) == {"prism-simple", "ycb-simple", "prism-clutter", "ycb-clutter"}


BASE = 'preset="tiny"\nrounds=2\nclients=2\nmin_clients=2\nround_timeout=10\neval_every=1\n'


@pytest.mark.parametrize(
    "text, words",
    [
        (
            'preset="tiny"\nrounds=2\nclients=2\nmin_clients=2\nround_timeout=10\neval_every=1\nround_timout=5\n',
            ["round_timout", *FIELDS],
        ),
        ('preset="tiny"\nrounds=2\nclients=2\nmin_clients=2\nround_timeout=10\n', ["eval_every"]),
        ('preset="tiny"\nrounds="two"\nclients=2\nmin_clients=2\nround_timeout=10\neval_every=1\n', ["rounds"]),
        ('preset="tiny"\nrounds=2\nclients=2\nmin_clients=3\nround_timeout=10\neval_every=1\n', ["min_clients"]),
        (
            'preset="tiny"\nrounds=2\nclients=1\nmin_clients=1\nround_timeout=10\neval_every=1\nsites=["kitchen"]\n',
            ["kitchen"],
        ),
        ("rounds = [", ["TOML"]),
        (BASE.replace('"tiny"', '"huge"'), ["unknown preset 'huge'", "paper"]),
        (BASE.replace("round_timeout=10", "round_timeout=inf"), ["round_timeout must be a finite number"]),
        (BASE.replace("round_timeout=10", "round_timeout=nan"), ["round_timeout must be a finite number"]),
        (BASE + 'aggregation="mean"\n', ["aggregation must be one of", "trimmed-mean"]),
        (
            BASE + 'aggregation="krum"\nmalicious_sites=1\n',
            ["krum with malicious_sites = 1 needs rounds of at least 5"],
        ),
        (BASE + "weight_cap=0.5\n", ["weight_cap must be 0 (off) or a finite number >= 1"]),
        (BASE + "screen_distance=inf\n", ["screen_distance must be 0 (off) or a finite number >= 1"]),
        (BASE + "trim_fraction=0.5\n", ["trim_fraction must be in [0, 0.5)"]),
        (BASE + 'expected_examples="many"\n', ["expected_examples must be int"]),
    ],
)
def test_bad_federation_files(tmp_path, text, words):
    path = tmp_path / "f.toml"
    path.write_text(text)
    with pytest.raises(UserError) as err:
        load_federation(path)
    for w in words:
        assert w in str(err.value)
    with pytest.raises(UserError, match="not found"):
        load_federation(tmp_path / "missing.toml")


def model(seed):
    rng = np.random.default_rng(seed)
    return {"w": rng.normal(size=(3, 2)).astype(np.float32), "count": np.array(seed * 10, dtype=np.int64)}


def test_weighted_average_is_the_example_weighted_mean():
    a, b = model(1), model(2)
    avg = weighted_average([(a, 1), (b, 3)])
    assert np.allclose(avg["w"], 0.25 * a["w"] + 0.75 * b["w"], atol=1e-7) and avg["w"].dtype == np.float32
    assert avg["count"] == 18 and avg["count"].dtype == np.int64 and isinstance(avg["count"], np.ndarray)
    assert np.array_equal(weighted_average([(a, 5)])["w"], a["w"])
    with pytest.raises(ValueError):
        weighted_average([])


def test_bad_updates_are_named():
    ref = model(0)
    assert update_problem(ref, model(1)) is None
    nan = model(1)
    nan["w"][0, 0] = np.nan
    assert "not finite" in update_problem(ref, nan)
    wrong = {**model(1), "w": np.zeros((2, 3), np.float32)}
    assert "shape" in update_problem(ref, wrong)
    assert "dtype" in update_problem(ref, {**model(1), "w": model(1)["w"].astype(np.float64)})
    assert "keys" in update_problem(ref, {"w": model(1)["w"]})


def test_a_saved_federation_reads_back_equal(tmp_path):
    fed = Federation("fed", "tiny", 3, 4, 3, 900.0, 1, ("prism-simple", "ycb-simple", "prism-clutter", "ycb-clutter"))
    path = save_federation(fed, tmp_path / "fed.toml")
    assert load_federation(path) == fed
    robust = Aggregation("bulyan", weight_cap=2.0, expected_examples=5000, malicious_sites=1)
    fed = Federation("big", "small", 3, 8, 7, 900.0, 0, aggregation=robust)
    assert load_federation(save_federation(fed, tmp_path / "big.toml")) == fed
    secure = Federation("secure", "tiny", 2, 2, 2, 60.0, 0, aggregation=Aggregation(secure_aggregation=True))
    assert load_federation(save_federation(secure, tmp_path / "secure.toml")) == secure
    assert not list(tmp_path.glob(".*.tmp"))  # written under a temporary name, then renamed


def test_site_threads_share_the_cores_among_co_located_sites(tmp_path):
    from client.threads import co_located_sites, site_threads

    assert site_threads(3, cores=2, sites=4) == 3  # --threads wins
    assert site_threads(0, cores=16, sites=4) == 4 and site_threads(0, cores=2, sites=4) == 1
    assert site_threads(0, cores=2, sites=1) == 2
    # a fake /proc: two SuperNodes (by path or bare name), one other process, one unreadable entry
    proc = tmp_path / "proc"
    for pid, argv in {"11": [b"/venv/bin/python", b"/venv/bin/flower-supernode", b"--insecure"],
                      "12": [b"flower-supernode", b"--port"], "13": [b"python", b"server"]}.items():  # fmt: skip
        (proc / pid).mkdir(parents=True)
        (proc / pid / "cmdline").write_bytes(b"\0".join(argv) + b"\0")
    (proc / "14").mkdir()
    (proc / "self").mkdir()
    assert co_located_sites(proc) == 2
    assert co_located_sites(tmp_path / "nowhere") == 1
