"""The typed settings that cross a federation's processes (shared/federation/settings.py): every
key declared once, read back by Flower's own parser, and Flower's app table in agreement."""

import tomllib
from pathlib import Path

import pytest
from flwr.common.config import parse_config_args

from shared.base.errors import UserError
from shared.federation.file import load_federation
from shared.federation.settings import NodeSettings, RoundSettings, RunSettings, config_args

ROOT = Path(__file__).resolve().parents[1]


def test_flowers_app_table_declares_exactly_the_run_settings_with_their_defaults_and_types():
    table = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["flwr"]["app"]["config"]
    ours = RunSettings().to_config()
    assert list(table) == list(ours)
    for key, value in ours.items():
        assert type(table[key]) is type(value) and table[key] == value, key


def test_run_settings_survive_flowers_parser_and_federation_json():
    fed = load_federation(ROOT / "deploy" / "federations" / "fed.toml")
    run = RunSettings.of(
        fed, eval_data=("/data/a b.mcap", "/data/c.mcap"), views=3, seed=5, vit_weights="/w/ü\\😀 'v'.st"
    )
    submitted = run.submission("/runs/x y", 4, "/runs/x y/rounds/round-0004.safetensors")
    parsed = parse_config_args([config_args(submitted.to_config())])  # what `flwr run --run-config` hands over
    assert RunSettings.from_config(parsed) == submitted
    assert RunSettings.from_config(parsed).eval_data == ("/data/a b.mcap", "/data/c.mcap")
    saved = RunSettings.from_json(submitted.to_json())
    assert saved == run and saved.run_dir == "" and saved.round_offset == 0  # the submission is not saved
    assert saved.aggregation_settings() == fed.aggregation


def test_a_round_and_a_node_round_trip_through_flowers_records():
    node = NodeSettings("ycb-clutter", "/sites/one", seed=2, ycb_root="/ycb", allow_preset=("tiny",), threads=1)
    assert NodeSettings.from_config(parse_config_args([config_args(node.to_config())])) == node
    assert NodeSettings.from_config({"scenario": "prism-simple", "data-dir": "/d"}).site_index == -1
    shared = RoundSettings("small", 40, 10, 1, 7).shared_config()
    assert "site-index" not in shared and "server-round" not in shared
    received = RoundSettings.from_config({**shared, "site-index": 3, "server-round": 2, "packed-keys": "float32"})
    assert (received.site_index, received.global_round) == (3, 12)


def test_a_missing_key_or_a_value_flower_cannot_carry_is_refused():
    with pytest.raises(ValueError, match="'preset' missing"):
        RoundSettings.from_config({"rounds": 1})
    with pytest.raises(UserError, match="cannot be passed to Flower"):
        config_args({"data-dir": 'a"b'})
    for text in ('{"preset": "tiny", "rounds": "many", "clients": 2}', "[]", "{}"):
        with pytest.raises(UserError, match="not the settings of a federated run"):
            RunSettings.from_json(text)
    with pytest.raises(UserError, match="must be true or false"):
        RunSettings.from_json('{"preset": "tiny", "rounds": 2, "clients": 2, "secure-aggregation": 1}')
