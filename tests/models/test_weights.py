"""Weights: save/load round trip, integrity check, no network."""

from __future__ import annotations

import socket

import pytest
import torch

from ccisac_bs.models import MODEL_NAMES, build_model, example_inputs
from ccisac_bs.models.weights import SOURCE_WEIGHTS_DIR, load_weights, read_metadata, save_weights


@pytest.mark.parametrize("name", ["v2eda", "mmfe"])
def test_round_trip(tmp_path, name, monkeypatch):
    model = build_model(name).eval()
    save_weights(model, name, tmp_path, extra={"note": "test"})

    def no_network(*a, **k):
        raise AssertionError("loading weights must not open a socket")

    monkeypatch.setattr(socket, "socket", no_network)
    loaded, meta = load_weights(name, tmp_path)
    assert meta["note"] == "test" and meta["params"] == sum(p.numel() for p in model.parameters())
    x = example_inputs(name, batch=2)
    with torch.no_grad():
        assert torch.equal(loaded(*x), model(*x))


def test_corrupt_and_missing_files(tmp_path):
    save_weights(build_model("echo-only"), "echo-only", tmp_path)
    (tmp_path / "echo-only.pt").write_bytes(b"garbage")
    with pytest.raises(ValueError, match="SHA-256"):
        load_weights("echo-only", tmp_path)
    with pytest.raises(FileNotFoundError, match="mmfe"):
        read_metadata("mmfe", tmp_path)
    with pytest.raises(ValueError, match="name"):
        save_weights(build_model("mmfe"), "bogus", tmp_path)


@pytest.mark.parametrize("name", MODEL_NAMES)
def test_shipped_weights_load_offline_and_run(name, monkeypatch):
    if not (SOURCE_WEIGHTS_DIR / f"{name}.json").is_file():
        pytest.skip(f"no shipped weights for {name}")

    def no_network(*a, **k):
        raise AssertionError("loading weights must not open a socket")

    monkeypatch.setattr(socket, "socket", no_network)
    model, meta = load_weights(name, SOURCE_WEIGHTS_DIR)
    assert meta["name"] == name and meta["training"]["split"] == "flight"
    with torch.no_grad():
        out = model(*example_inputs(name, batch=2))
    assert out.shape == (2, 2) and torch.all((out >= 0) & (out <= 1))
