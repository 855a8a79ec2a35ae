"""Atomic saves, artefacts loaded with a clear error, and the settings-keyed cache (metarl.io)."""

import dataclasses
import logging

import pytest
import torch

from metarl.io import BrokenArtefact, atomic_save, cached, load_artefact


def test_load_artefact_names_the_file_and_what_is_wrong(tmp_path):
    good = tmp_path / "good.pt"
    atomic_save({"a": torch.arange(3), "b": 1}, good)
    assert torch.equal(load_artefact(good, "thing", ("a", "b"))["a"], torch.arange(3))
    assert not list(tmp_path.glob(".*tmp*"))  # no temporary file left behind
    with pytest.raises(FileNotFoundError, match="no thing at .*absent.pt"):
        load_artefact(tmp_path / "absent.pt", "thing")
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes(good.read_bytes()[: len(good.read_bytes()) // 2])
    foreign = tmp_path / "foreign.pt"
    foreign.write_text("not a checkpoint\n")
    for path in (truncated, foreign):
        with pytest.raises(BrokenArtefact, match=f"{path.name} is not a readable thing"):
            load_artefact(path, "thing")
    with pytest.raises(BrokenArtefact, match=r"good.pt is not a thing: it has no \['c'\]"):
        load_artefact(good, "thing", ("a", "c"))


def test_cache_builds_once_loads_after_and_rebuilds_a_broken_entry(tmp_path, caplog):
    path = tmp_path / "entry.pt"
    builds = []

    def build():
        builds.append(1)
        atomic_save({"value": torch.tensor(7.0)}, path)
        return 7.0

    def load(p):
        return float(load_artefact(p, "entry", ("value",))["value"])

    assert cached(path, load, build, "entry") == 7.0 and len(builds) == 1
    assert cached(path, load, build, "entry") == 7.0 and len(builds) == 1  # loaded, not rebuilt
    path.write_bytes(path.read_bytes()[:40])
    with caplog.at_level(logging.WARNING, logger="metarl.io"):
        assert cached(path, load, build, "entry") == 7.0
    assert len(builds) == 2 and "broken" in caplog.text and "entry.pt" in caplog.text
    assert cached(path, lambda p: None, build, "entry") == 7.0 and len(builds) == 3  # an incomplete entry is finished


def test_a_truncated_cgan_cache_entry_is_retrained_to_the_same_weights(tmp_path):
    from metarl.data.steady_state import SteadyStateDataConfig
    from metarl.modules.cgan import CGANConfig
    from metarl.training.cgan import CGANTrainConfig, ensure_cgan, load_cgan

    settings = (
        SteadyStateDataConfig(n_samples=256, samples_per_period=32),
        CGANConfig(hidden=16),
        CGANTrainConfig(steps=5, batch_size=32),
    )
    path = ensure_cgan(*settings, tmp_path, progress=False)
    first = load_cgan(path)[0].state_dict()
    path.write_bytes(path.read_bytes()[:1000])
    with pytest.raises(BrokenArtefact, match=path.name):
        load_cgan(path)
    assert ensure_cgan(*settings, tmp_path, progress=False) == path
    again = load_cgan(path)[0].state_dict()
    assert first.keys() == again.keys() and all(torch.equal(first[k], again[k]) for k in first)
    other = dataclasses.replace(settings[2], steps=6)
    assert (
        ensure_cgan(settings[0], settings[1], other, tmp_path, progress=False) != path
    )  # other settings, another entry
