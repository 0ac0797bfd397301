"""Every bad-input case the validator promises, each with its specific message."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from plcql_ray.data import DatasetError, validate_dataset
from plcql_ray.data.schema import CARD_FILE, CARD_METADATA_KEY, Column, sha256_file, to_arrow_array


def _rewrite_shard(path, fn, shard=0, fix_checksum=True):
    """Apply fn(table) -> table to a shard, keep the card metadata, fix the checksum."""
    card = json.loads((path / CARD_FILE).read_text())
    f = path / card["shards"][shard]["file"]
    table = pq.read_table(f)
    meta = table.schema.metadata
    table = fn(table)
    if table.schema.metadata is None or CARD_METADATA_KEY not in table.schema.metadata:
        table = table.replace_schema_metadata(meta)
    pq.write_table(table, f)
    if fix_checksum:
        card["shards"][shard]["sha256"] = sha256_file(f)
        card["shards"][shard]["bytes"] = f.stat().st_size
        (path / CARD_FILE).write_text(json.dumps(card))


def _edit_card(path, fn):
    card = json.loads((path / CARD_FILE).read_text())
    fn(card)
    (path / CARD_FILE).write_text(json.dumps(card))


def _set_column(table, name, values, col: Column):
    i = table.schema.get_field_index(name)
    return table.set_column(
        i, pa.field(name, col.arrow_type(), nullable=False), to_arrow_array(col, values)
    )


def _col(table, name):
    c = table.column(name).combine_chunks()
    return c.to_numpy_ndarray() if hasattr(c, "to_numpy_ndarray") else c.to_numpy()


def _expect(path, pattern):
    with pytest.raises(DatasetError, match=pattern):
        validate_dataset(path)


def test_sound_dataset_passes(synthetic_dataset):
    path, card, _ = synthetic_dataset
    assert validate_dataset(path).transitions == card.transitions == 30


def test_missing_column(synthetic_dataset):
    path, _, _ = synthetic_dataset
    _rewrite_shard(path, lambda t: t.drop_columns(["reward"]))
    _expect(path, r"part-00000\.parquet: missing column 'reward'")


def test_extra_column(synthetic_dataset):
    path, _, _ = synthetic_dataset
    _rewrite_shard(path, lambda t: t.append_column("bonus", pa.array(np.zeros(t.num_rows))))
    _expect(path, r"part-00000\.parquet: unexpected column 'bonus'")


def test_wrong_dtype(synthetic_dataset):
    path, _, _ = synthetic_dataset
    _rewrite_shard(
        path,
        lambda t: _set_column(
            t, "reward", _col(t, "reward").astype(np.float64), Column("reward", np.dtype("f8"), ())
        ),
    )
    _expect(path, r"column 'reward': expected float, found double")


def test_wrong_tensor_dtype(synthetic_dataset):
    path, _, _ = synthetic_dataset
    _rewrite_shard(
        path,
        lambda t: _set_column(
            t, "obs", _col(t, "obs").astype(np.float64), Column("obs", np.dtype("f8"), (2, 6))
        ),
    )
    _expect(path, r"column 'obs': expected dtype float, found double")


def test_wrong_shape(synthetic_dataset):
    path, _, _ = synthetic_dataset
    _rewrite_shard(
        path,
        lambda t: _set_column(
            t, "obs", _col(t, "obs")[:, :, :5], Column("obs", np.dtype("f4"), (2, 5))
        ),
    )
    _expect(path, r"column 'obs': expected shape \[2, 6\], found \[2, 5\]")


def test_nan(synthetic_dataset):
    path, _, _ = synthetic_dataset

    def f(t):
        r = _col(t, "reward").copy()
        r[3] = np.nan
        return _set_column(t, "reward", r, Column("reward", np.dtype("f4"), ()))

    _rewrite_shard(path, f)
    _expect(path, r"column 'reward': NaN or inf at row 3")


def test_inf_in_tensor(synthetic_dataset):
    path, _, _ = synthetic_dataset

    def f(t):
        o = _col(t, "next_state").copy()
        o[2, 1] = np.inf
        return _set_column(t, "next_state", o, Column("next_state", np.dtype("f4"), (10,)))

    _rewrite_shard(path, f)
    _expect(path, r"column 'next_state': NaN or inf at row 2")


def test_card_agent_count_disagrees(synthetic_dataset):
    path, _, _ = synthetic_dataset

    def f(c):
        c["agent_ids"].append("a2")
        c["obs_sizes"].append(6)
        c["action_sizes"].append(3)
        c["action_low"].append([-1.0] * 3)
        c["action_high"].append([1.0] * 3)

    _edit_card(path, f)
    _expect(path, r"column 'obs': expected shape \[3, 6\], found \[2, 6\]")


def test_card_sizes_disagree(synthetic_dataset):
    path, _, _ = synthetic_dataset
    _edit_card(path, lambda c: c.update(state_size=11))
    _expect(path, r"column 'state': expected shape \[11\], found \[10\]")


def test_card_row_count_disagrees(synthetic_dataset):
    path, _, _ = synthetic_dataset
    _edit_card(path, lambda c: c["shards"][0].update(rows=99))
    _expect(path, r"part-00000\.parquet: card says 99 rows, file has 15")


def test_card_total_transitions_disagrees(synthetic_dataset):
    path, _, _ = synthetic_dataset
    _edit_card(path, lambda c: c.update(transitions=31))
    _expect(path, r"field 'transitions' is 31, shards hold 30 rows")


def test_card_metadata_disagrees(synthetic_dataset):
    path, _, _ = synthetic_dataset
    _edit_card(path, lambda c: c.update(quality="expert"))
    _expect(path, r"card in schema metadata disagrees with card\.json")


def test_checksum_mismatch(synthetic_dataset):
    path, _, _ = synthetic_dataset
    _rewrite_shard(path, lambda t: t.slice(0, t.num_rows), fix_checksum=False)
    size = (path / "part-00000.parquet").stat().st_size
    _edit_card(path, lambda c: c["shards"][0].update(sha256="0" * 64, bytes=size))
    _expect(path, r"part-00000\.parquet: checksum mismatch")


def test_size_mismatch(synthetic_dataset):
    path, _, _ = synthetic_dataset
    _edit_card(path, lambda c: c["shards"][0].update(bytes=c["shards"][0]["bytes"] + 1))
    _expect(path, r"part-00000\.parquet: size: card says \d+ bytes, file has \d+")


def test_truncated_file(synthetic_dataset):
    path, card, _ = synthetic_dataset
    f = path / card.shards[1]["file"]
    data = f.read_bytes()
    f.write_bytes(data[: len(data) // 2])
    _edit_card(path, lambda c: c["shards"][1].update(sha256=sha256_file(f), bytes=f.stat().st_size))
    _expect(path, r"part-00001\.parquet: unreadable Parquet file \(truncated\?\)")


def test_missing_shard_file(synthetic_dataset):
    path, card, _ = synthetic_dataset
    (path / card.shards[1]["file"]).unlink()
    _expect(path, r"part-00001\.parquet: missing \(listed in card\.json\)")


def test_unlisted_shard(synthetic_dataset):
    path, card, _ = synthetic_dataset
    (path / "part-00009.parquet").write_bytes((path / card.shards[0]["file"]).read_bytes())
    _expect(path, r"part-00009\.parquet: shard not listed in card\.json")


def test_empty_dataset(synthetic_dataset):
    path, card, _ = synthetic_dataset
    for s in card.shards:
        (path / s["file"]).unlink()
    _edit_card(path, lambda c: c.update(shards=[], transitions=0, episodes=0))
    _expect(path, r"dataset is empty")


def test_writer_refuses_empty_dataset(tmp_path):
    from plcql_ray.data.writer import DatasetWriter
    from tests.conftest import synthetic_card

    with (
        pytest.raises(DatasetError, match="no episodes were written"),
        DatasetWriter(tmp_path / "e", synthetic_card()),
    ):
        pass
    assert not (tmp_path / "e").exists()


def test_next_obs_not_following_obs(synthetic_dataset):
    path, _, _ = synthetic_dataset

    def f(t):
        o = _col(t, "next_obs").copy()
        o[1, 0, 0] += 1.0
        return _set_column(t, "next_obs", o, Column("next_obs", np.dtype("f4"), (2, 6)))

    _rewrite_shard(path, f)
    _expect(path, r"column 'next_obs': row 1 differs from the next row's 'obs' inside episode 0")


def test_t_not_consecutive(synthetic_dataset):
    path, _, _ = synthetic_dataset

    def f(t):
        tt = _col(t, "t").copy()
        tt[2] = 7
        return _set_column(t, "t", tt, Column("t", np.dtype("i4"), ()))

    _rewrite_shard(path, f)
    _expect(path, r"column 't': not consecutive from 0 in episode 0 \(row 2\)")


def test_non_zero_padding(synthetic_dataset):
    path, _, _ = synthetic_dataset

    def f(t):
        o = _col(t, "obs").copy()
        o[0, 0, 5] = 1.0  # agent 0 has 4 obs entries
        return _set_column(t, "obs", o, Column("obs", np.dtype("f4"), (2, 6)))

    _rewrite_shard(path, f)
    _expect(path, r"column 'obs': agent 0 has non-zero padding")


def test_bad_card_json(synthetic_dataset):
    path, _, _ = synthetic_dataset
    (path / CARD_FILE).write_text("{not json")
    _expect(path, r"card\.json: not valid JSON")


def test_card_field_wrong_type(synthetic_dataset):
    path, _, _ = synthetic_dataset
    _edit_card(path, lambda c: c.update(obs_sizes="4,6"))
    _expect(path, r"card\.json: field 'obs_sizes': expected a list of int")


def test_cli_validate_exit_codes(synthetic_dataset, capsys):
    path, _, _ = synthetic_dataset
    ok = subprocess.run(
        [sys.executable, "-m", "plcql_ray.data", "validate", str(path)],
        capture_output=True,
        text=True,
    )
    assert ok.returncode == 0 and "OK" in ok.stdout
    _edit_card(path, lambda c: c.update(transitions=5))
    from plcql_ray.data.__main__ import main  # the error path in-process (no start-up)

    capsys.readouterr()
    assert main(["validate", str(path)]) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and "field 'transitions' is 5" in lines[0]


def test_legal_mask_must_be_zero_or_one(tmp_path):
    from tests.conftest import synthetic_card, write_synthetic

    path = tmp_path / "d"
    write_synthetic(path, card=synthetic_card(discrete=True))

    def f(t):
        m = _col(t, "legal_actions").copy()
        m[4, 0, 0] = 2
        return _set_column(t, "legal_actions", m, Column("legal_actions", np.dtype("u1"), (2, 5)))

    _rewrite_shard(path, f)
    _expect(path, r"column 'legal_actions': expected 0/1, found another value at row 4")


def test_cli_list_shows_cached_datasets(tmp_path):
    from tests.conftest import write_synthetic

    root = tmp_path / "datasets"
    card, _ = write_synthetic(root / "test-synthetic" / "random")
    out = subprocess.run(
        [sys.executable, "-m", "plcql_ray.data", "list", "--root", str(root)],
        capture_output=True,
        text=True,
        check=True,
    ).stdout
    line = next(ln for ln in out.splitlines() if ln.startswith("test/synthetic"))
    assert "random" in line and " 30 " in f" {line} " and "MiB" in line
    assert f"{card.returns['mean']:.2f}" in line


def test_edited_value_with_a_mended_checksum(synthetic_dataset):
    """A valid-looking edit (first state of an episode, nothing else depends on it) with
    the file checksum recomputed is still caught: the decoded values' digest."""
    path, _, _ = synthetic_dataset

    def f(t):
        s = _col(t, "state").copy()
        s[0, 0] += 0.5
        return _set_column(t, "state", s, Column("state", np.dtype("f4"), (10,)))

    _rewrite_shard(path, f)
    _expect(path, r"part-00000\.parquet: content digest mismatch")


def test_card_without_content_digests_still_validates(synthetic_dataset):
    """Cards written before the decoded-value digests existed."""
    path, card, _ = synthetic_dataset
    assert all(len(s["content_sha256"]) == 64 for s in card.shards)
    _edit_card(path, lambda c: [s.pop("content_sha256") for s in c["shards"]])
    assert validate_dataset(path).transitions == card.transitions
