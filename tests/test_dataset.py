"""Shards, manifest and loader of foothold.dataset (the cell-means part is tested in test_cells.py)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from foothold import dataset


def synthetic_shard(rng: np.random.Generator, n_trials: int, *, first_trial: int = 0, n_padding: int = 0):
    """Shard arrays of the schema with random values; the last ``n_padding`` rows are padding."""
    arrays = {}
    for name, spec in dataset.TRIAL_FIELDS.items():
        shape = (n_trials, *spec.shape)
        if spec.dtype.startswith("float"):
            arrays[name] = rng.normal(size=shape).astype(spec.dtype)
        else:
            arrays[name] = rng.integers(0, 4, size=shape).astype(spec.dtype)
    trial = np.arange(first_trial, first_trial + n_trials, dtype=np.int64)
    trial[n_trials - n_padding:] = -1
    arrays["trial"] = trial
    return arrays


def write_dataset(tmp_path, shards, *, complete=True):
    records = [dataset.write_shard(tmp_path, i, arrays)._asdict() for i, arrays in enumerate(shards)]
    dataset.write_manifest(tmp_path, {
        "format": dataset.DATASET_FORMAT, "shards": records, "n_shards": len(shards),
        "counts": dataset.summarise_counts(records), "complete": complete,
    })
    return records


def test_encode_shard_is_deterministic_and_loadable(rng):
    arrays = synthetic_shard(rng, 5)
    first = dataset.encode_shard(arrays)
    again = dataset.encode_shard({k: arrays[k].copy() for k in reversed(list(arrays))})
    assert first == again  # member order and timestamps never depend on the call
    import io

    with np.load(io.BytesIO(first)) as npz:
        for name, value in arrays.items():
            np.testing.assert_array_equal(npz[name], value)


def test_load_samples_flattens_feet_and_drops_padding(tmp_path, rng):
    shard0 = synthetic_shard(rng, 4)
    shard1 = synthetic_shard(rng, 4, first_trial=4, n_padding=1)
    write_dataset(tmp_path, [shard0, shard1])
    samples = dataset.load_samples(tmp_path)
    n = (4 + 3) * dataset.N_FEET
    assert set(dataset.SAMPLE_FIELDS) <= set(samples)
    assert all(v.shape[0] == n for v in samples.values())
    np.testing.assert_array_equal(samples["trial"], np.repeat(np.arange(7), 6))
    np.testing.assert_array_equal(samples["leg"], np.tile(np.arange(6), 7))
    # trial 5 = shard 1, row 1; foot 2 -> sample 5 * 6 + 2
    row = 5 * 6 + 2
    np.testing.assert_array_equal(
        [samples["k1"][row], samples["k2"][row], samples["k3"][row], samples["k4"][row]],
        shard1["features"][1, 2],
    )
    assert samples["slippage"][row] == shard1["slippage"][1, 2]
    assert samples["status"][row] == shard1["status"][1, 2]
    assert samples["height"][row] == shard1["height"][1]
    np.testing.assert_array_equal(samples["p_end"][row], shard1["p_end"][1, 2])
    assert samples["k1"].dtype == np.float32 and samples["status"].dtype == np.int8


def test_nonfinite_samples_are_counted_and_kept(tmp_path, rng):
    shard = synthetic_shard(rng, 3)
    shard["status"][:] = 0
    shard["slippage"][1, 4] = np.nan
    shard["p_end"][2, 0, 1] = np.inf
    record = dataset.write_shard(tmp_path, 0, shard)
    assert record.n_nonfinite == 2
    assert record.status_counts == {"0": 18}
    write_dataset(tmp_path, [shard])
    samples = dataset.load_samples(tmp_path)
    assert samples["slippage"].size == 18  # never silently dropped
    assert np.isnan(samples["slippage"][1 * 6 + 4])


def test_corrupt_shard_is_refused(tmp_path, rng):
    records = write_dataset(tmp_path, [synthetic_shard(rng, 3)])
    path = tmp_path / records[0]["name"]
    data = bytearray(path.read_bytes())
    data[-40] ^= 0xFF
    path.write_bytes(bytes(data))
    with pytest.raises(dataset.DatasetError, match="corrupt"):
        dataset.load_samples(tmp_path)
    path.unlink()
    with pytest.raises(dataset.DatasetError, match="missing"):
        dataset.load_samples(tmp_path)


def test_incomplete_and_foreign_folders_are_refused(tmp_path, rng):
    write_dataset(tmp_path, [synthetic_shard(rng, 3)], complete=False)
    with pytest.raises(dataset.DatasetError, match="unfinished"):
        dataset.load_samples(tmp_path)
    assert dataset.load_samples(tmp_path, allow_incomplete=True)["k1"].size == 18
    with pytest.raises(dataset.DatasetError, match="manifest"):
        dataset.load_samples(tmp_path / "nowhere")
    (tmp_path / dataset.MANIFEST_NAME).write_text(json.dumps({"format": "other"}))
    with pytest.raises(dataset.DatasetError, match="format"):
        dataset.load_samples(tmp_path)


@pytest.mark.parametrize("breakage", ["missing", "extra", "dtype", "shape", "all_padding"])
def test_bad_shard_arrays_raise_before_touching_disk(tmp_path, rng, breakage):
    good = synthetic_shard(rng, 3)
    dataset.write_shard(tmp_path, 0, good)
    before = (tmp_path / dataset.shard_name(0)).read_bytes()
    bad = dict(good)
    if breakage == "missing":
        del bad["slippage"]
    elif breakage == "extra":
        bad["surprise"] = np.zeros(3)
    elif breakage == "dtype":
        bad["slippage"] = bad["slippage"].astype(np.float64)
    elif breakage == "shape":
        bad["features"] = bad["features"][:, :, :3]
    else:
        bad["trial"] = np.full(3, -1, dtype=np.int64)
    with pytest.raises(dataset.DatasetError):
        dataset.write_shard(tmp_path, 0, bad)
    assert (tmp_path / dataset.shard_name(0)).read_bytes() == before


def test_schema_has_units_for_every_field():
    described = dataset.schema()
    assert set(described) == set(dataset.TRIAL_FIELDS)
    assert all(entry["unit"] for entry in described.values())
    assert described["slippage"]["shape"] == ["trials", 6]


def test_status_codes_have_one_owner():
    """trials sets, dataset documents and every reader filters on the one table of
    foothold.status; the schema's documentation lists every code."""
    from foothold import status, trials

    assert trials.STATUS is status.STATUS
    doc = dataset.TRIAL_FIELDS["status"].doc
    assert all(f"{code} {name}" in doc for name, code in status.STATUS.items())


# --- the manifest checked on load (issue 14) ---------------------------------------------

def _manifest(tmp_path):
    return json.loads((tmp_path / dataset.MANIFEST_NAME).read_text())


def _rewrite(tmp_path, manifest):
    (tmp_path / dataset.MANIFEST_NAME).write_text(json.dumps(manifest))


@pytest.mark.parametrize("damage, message", [
    ("complete_but_short", "says complete but lists 1 of 2 shards"),
    ("listed_twice", "more than once"),
    ("counts", "do not add up"),
    ("n_shards", "n_shards must be a positive integer"),
    ("path", "expected 'shard_00001.npz'"),
    ("index", "not in 0..1"),
    ("status_sum", "status counts do not add up"),
    ("no_sha", "no sha256"),
    ("complete_type", "complete must be true or false"),
    ("record_keys", "exactly the keys"),
    ("n_trials", "trials planned"),
])
def test_a_manifest_that_does_not_add_up_is_refused(tmp_path, rng, damage, message):
    write_dataset(tmp_path, [synthetic_shard(rng, 3), synthetic_shard(rng, 3, first_trial=3)])
    manifest = _manifest(tmp_path)
    shards = manifest["shards"]
    if damage == "complete_but_short":
        del shards[1]
        manifest["counts"] = dataset.summarise_counts(shards)
    elif damage == "listed_twice":
        shards[1] = dict(shards[0])
        manifest["counts"] = dataset.summarise_counts(shards)
    elif damage == "counts":
        manifest["counts"]["samples"] += 6
    elif damage == "n_shards":
        manifest["n_shards"] = "2"
    elif damage == "path":
        shards[1]["name"] = "../" + shards[1]["name"]
    elif damage == "index":
        shards[1]["index"] = 7
    elif damage == "status_sum":
        code = next(iter(shards[0]["status_counts"]))
        shards[0]["status_counts"][code] += 1
    elif damage == "no_sha":
        shards[0]["sha256"] = None
    elif damage == "complete_type":
        manifest["complete"] = "yes"
    elif damage == "record_keys":
        shards[0]["extra"] = 1
    else:
        manifest["n_trials"] = 7
    _rewrite(tmp_path, manifest)
    with pytest.raises(dataset.DatasetError, match=message):
        dataset.load_samples(tmp_path)


def test_shard_content_must_agree_with_its_record(tmp_path, rng):
    """A record whose counts were edited consistently (sums still add up) but no longer
    describe the shard's content; and a trial that two shards both claim."""
    write_dataset(tmp_path, [synthetic_shard(rng, 3)])
    manifest = _manifest(tmp_path)
    counts = manifest["shards"][0]["status_counts"]
    codes = sorted(counts)
    counts[codes[0]] -= 1
    counts["9"] = counts.get("9", 0) + 1
    manifest["counts"] = dataset.summarise_counts(manifest["shards"])
    _rewrite(tmp_path, manifest)
    with pytest.raises(dataset.DatasetError, match="do not match its content"):
        dataset.load_samples(tmp_path)
    write_dataset(tmp_path, [synthetic_shard(rng, 3), synthetic_shard(rng, 3, first_trial=2)])
    with pytest.raises(dataset.DatasetError, match="more than one shard"):
        dataset.load_samples(tmp_path)


def test_fit_refuses_a_manifest_that_lost_a_record(tmp_path, rng, capsys):
    from foothold import cli

    data = tmp_path / "data"
    data.mkdir()
    write_dataset(data, [synthetic_shard(rng, 3), synthetic_shard(rng, 3, first_trial=3)])
    manifest = _manifest(data)
    del manifest["shards"][1]
    manifest["counts"] = dataset.summarise_counts(manifest["shards"])
    _rewrite(data, manifest)
    assert cli.main(["fit", "--data", str(data), "--out", str(tmp_path / "fit")]) == 2
    assert "says complete but lists 1 of 2 shards" in capsys.readouterr().err
    assert not (tmp_path / "fit").exists()


def test_the_manifest_changes_only_under_the_folder_lock(tmp_path, rng):
    from foothold import runs

    write_dataset(tmp_path, [synthetic_shard(rng, 3)])
    before = (tmp_path / dataset.MANIFEST_NAME).read_bytes()
    with pytest.raises(runs.RunError, match="lock"):
        dataset.update_manifest(tmp_path, lambda m: {**m, "complete": False})
    assert (tmp_path / dataset.MANIFEST_NAME).read_bytes() == before
    lock = runs.RunLock.acquire(tmp_path)
    try:
        dataset.update_manifest(tmp_path, lambda m: {**m, "note": "changed"})
    finally:
        lock.release()
    assert _manifest(tmp_path)["note"] == "changed"
