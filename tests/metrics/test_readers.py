"""The JSONL / CSV readers: fast and line-by-line paths agree; encodings, ids, odd lines."""

import json

import numpy as np
import pytest

from recapa_jax.metrics import LogFormatError, metrics_from_log, read_log, steps_to_episodes
from recapa_jax.metrics.io import readers

COLS = ("episode", "step", "error_action", "error_subgoal", "subgoal_id", "horizon", "family")


def rows(seed=0, E=40, strings=False):
    rng = np.random.default_rng(seed)
    out = []
    for i in range(E):
        L = int(rng.integers(3, 15))
        fam = ["pick", "heat, then cool", 'say "hi"', "cool"][i % 4] if strings else i % 3
        for t in range(L):
            out.append(
                {
                    "episode": f"run-{i:03d}" if strings else i,
                    "step": t,
                    "error_action": int(rng.random() < 0.2),
                    "error_subgoal": bool(rng.random() < 0.1),
                    "subgoal_id": t // 5,
                    "horizon": 1 + i % 4,
                    "family": fam,
                    "score": float(rng.random()),
                }
            )
    return out


def write_jsonl(path, rs, **dumps):
    with open(path, "w", encoding="utf-8") as fh:
        for r in rs:
            fh.write(json.dumps(r, **dumps) + "\n")


def write_csv(path, rs, encoding="utf-8", newline="\n", quote=False):
    keys = list(rs[0])
    with open(path, "w", encoding=encoding, newline="") as fh:
        fh.write(",".join(keys) + newline)
        for r in rs:
            vals = [str(r[k]) for k in keys]
            if quote:
                vals = ['"' + v.replace('"', '""') + '"' for v in vals]
            fh.write(",".join(vals) + newline)


def same_table(a, b):
    np.testing.assert_array_equal(a.episode_ids, b.episode_ids)
    np.testing.assert_array_equal(a.lengths, b.lengths)
    for k in a.errors:
        np.testing.assert_array_equal(a.errors[k], b.errors[k])
    assert set(a.context) == set(b.context)
    for k in a.context:
        np.testing.assert_array_equal(a.context[k], b.context[k])


@pytest.fixture
def small_blocks(monkeypatch):
    monkeypatch.setattr(readers, "_CHUNK_BYTES", 1500)  # many blocks, odd boundaries


@pytest.mark.parametrize("strings", [False, True])
def test_fast_and_line_by_line_jsonl_agree(tmp_path, small_blocks, monkeypatch, strings):
    rs = rows(1, strings=strings)
    write_jsonl(tmp_path / "a.jsonl", rs)
    fast = read_log(tmp_path / "a.jsonl")
    monkeypatch.setattr(readers, "_jsonl_fast", lambda *a, **k: False)
    slow = read_log(tmp_path / "a.jsonl")
    same_table(fast, slow)
    assert fast.lengths.sum() == len(rs)
    if strings:  # string values with commas and quotes (escaped) went line by line
        assert "heat, then cool" in set(fast.context["category"].tolist())
        assert 'say "hi"' in set(fast.context["category"].tolist())


def test_fast_and_line_by_line_csv_agree(tmp_path, small_blocks, monkeypatch):
    rs = rows(6, strings=True)
    plain = [dict(r, family=r["family"].replace(",", ";").replace('"', "'")) for r in rs]
    write_csv(tmp_path / "a.csv", plain)
    fast = read_log(tmp_path / "a.csv")
    monkeypatch.setattr(readers, "_csv_fast", lambda *a, **k: False)
    same_table(fast, read_log(tmp_path / "a.csv"))
    assert fast.lengths.sum() == len(rs)


def test_other_json_layouts_read_the_same(tmp_path, small_blocks):
    rs = rows(2)
    write_jsonl(tmp_path / "a.jsonl", rs)
    write_jsonl(tmp_path / "compact.jsonl", rs, separators=(",", ":"))
    shuffled = [dict(reversed(list(r.items()))) if i % 7 == 0 else r for i, r in enumerate(rs)]
    write_jsonl(tmp_path / "order.jsonl", shuffled)
    spaced = (tmp_path / "a.jsonl").read_text().replace(", ", " ,\t").replace("\n", " \r\n\n")
    (tmp_path / "spaced.jsonl").write_text(spaced)
    ref = read_log(tmp_path / "a.jsonl")
    for name in ("compact", "order", "spaced"):
        same_table(ref, read_log(tmp_path / f"{name}.jsonl"))


def test_csv_quoting_bom_crlf_and_blank_lines(tmp_path, small_blocks):
    rs = rows(3, strings=True)
    plain = [dict(r, family=r["family"].replace(",", ";").replace('"', "'")) for r in rs]
    write_csv(tmp_path / "plain.csv", plain)
    ref = read_log(tmp_path / "plain.csv")
    write_csv(tmp_path / "bom.csv", plain, encoding="utf-8-sig", newline="\r\n")
    same_table(ref, read_log(tmp_path / "bom.csv"))
    text = (tmp_path / "plain.csv").read_text().splitlines(keepends=True)
    blanky = text[:5] + ["\n", "  \n", ",,,,,,,\n"] + text[5:]
    (tmp_path / "blank.csv").write_text("".join(blanky))
    same_table(ref, read_log(tmp_path / "blank.csv"))
    # quoting (commas and quotes inside fields) switches to the csv module mid-file
    write_csv(tmp_path / "quoted.csv", rs, quote=True)
    q = read_log(tmp_path / "quoted.csv")
    np.testing.assert_array_equal(q.lengths, ref.lengths)
    assert "heat, then cool" in set(q.context["category"].tolist())
    mixed = text[:40] + ['"' + text[40].replace(",", '","').rstrip("\n") + '"\n'] + text[41:]
    (tmp_path / "late_quote.csv").write_text("".join(mixed))
    same_table(ref, read_log(tmp_path / "late_quote.csv"))


def test_bom_jsonl_and_utf8_text(tmp_path):
    rs = rows(4, E=5, strings=True)
    for r in rs:
        if r["episode"] == "run-000":
            r["family"] = "café"
    with open(tmp_path / "bom.jsonl", "w", encoding="utf-8-sig") as fh:
        for r in rs:
            fh.write(json.dumps(r, ensure_ascii=False) + "\n")
    t = read_log(tmp_path / "bom.jsonl")
    assert t.episode_ids[0] == "run-000" and "café" in set(t.context["category"].tolist())
    (tmp_path / "bad.csv").write_bytes(
        b"episode,step,error_action,error_subgoal\n0,0,0,0\n0,1,\xff,0\n"
    )
    with pytest.raises(LogFormatError, match="line 3 is not valid UTF-8"):
        read_log(tmp_path / "bad.csv")
    # lines ended by a bare carriage return: the csv module's error, as one line
    (tmp_path / "cr.csv").write_bytes(b"episode,step,error_action,error_subgoal\r0,0,0,0\r")
    with pytest.raises(LogFormatError, match="line 1 \\(the header\\): new-line character"):
        read_log(tmp_path / "cr.csv")


def test_json_ids_keep_their_type(tmp_path):
    rs = [{"episode": 1, "step": t, "error_action": 0, "error_subgoal": 0} for t in range(3)]
    rs += [{"episode": "1", "step": t, "error_action": 1, "error_subgoal": 0} for t in range(2)]
    write_jsonl(tmp_path / "ids.jsonl", rs)
    t = read_log(tmp_path / "ids.jsonl")
    assert t.episode_ids.tolist() == [1, "1"]
    np.testing.assert_array_equal(t.lengths, [3, 2])
    assert any('1 and "1" are two different ids' in n for n in t.notes)
    r = metrics_from_log(tmp_path / "ids.jsonl", k=1, n_resamples=0, warn=False)
    assert r["action"].n_episodes == 2 and r["action"].n_cases == 1
    assert any("mixes strings" in n for n in r["action"].notes)
    # the same for a table given as Python lists; and 1 == 1.0 (both numbers)
    table = {
        "episode": [1, 1, "1", 2.0, 2],
        "step": [0, 1, 0, 0, 1],
        "error_action": [0] * 5,
        "error_subgoal": [0] * 5,
    }
    t = steps_to_episodes(table)
    assert t.episode_ids.tolist() == [1, "1", 2.0]
    np.testing.assert_array_equal(t.lengths, [2, 1, 2])
    # CSV has no types: "01" and "1" are two texts
    (tmp_path / "ids.csv").write_text(
        "episode,step,error_action,error_subgoal\n1,0,0,0\n01,0,0,0\n"
    )
    assert read_log(tmp_path / "ids.csv").episode_ids.tolist() == ["1", "01"]


def test_values_of_every_kind(tmp_path):
    lines = [
        '{"episode": "a", "step": 0.0, "error_action": true, "error_subgoal": "no", "horizon": 2}',
        '{"episode": "a", "step": 1, "error_action": false, "error_subgoal": "yes", "horizon": 2}',
        '{"episode": -123456789012, "step": 0e0, "error_action": 1, "error_subgoal": 0, '
        '"horizon": 3}',
    ]
    (tmp_path / "kinds.jsonl").write_text("\n".join(lines) + "\n")
    t = read_log(tmp_path / "kinds.jsonl")
    assert t.episode_ids.tolist() == ["a", -123456789012]
    np.testing.assert_array_equal(t.errors["action"], [[True, False], [True, False]])
    np.testing.assert_array_equal(t.errors["subgoal"], [[False, True], [False, False]])
    np.testing.assert_array_equal(t.context["horizon"], [2, 3])
    (tmp_path / "null.jsonl").write_text(lines[0] + "\n" + lines[1].replace("false", "null") + "\n")
    with pytest.raises(ValueError, match="'error_action' at line 2 has value None"):
        read_log(tmp_path / "null.jsonl")
    (tmp_path / "nest.jsonl").write_text(lines[0] + "\n" + lines[1].replace("2}", "[2]}") + "\n")
    with pytest.raises(ValueError, match="horizon"):
        read_log(tmp_path / "nest.jsonl")


def test_error_lines_are_right_after_blank_lines(tmp_path, small_blocks):
    rs = rows(5)
    text = "".join(json.dumps(r) + "\n" + ("\n" if i % 9 == 0 else "") for i, r in enumerate(rs))
    lines = text.split("\n")
    bad = 97
    while not lines[bad - 1]:
        bad += 1
    lines[bad - 1] = (
        lines[bad - 1]
        .replace('"error_action": 0', '"error_action": 7')
        .replace('"error_action": 1', '"error_action": 7')
    )
    (tmp_path / "bad.jsonl").write_text("\n".join(lines))
    with pytest.raises(ValueError, match=f"'error_action' at line {bad} has value 7"):
        read_log(tmp_path / "bad.jsonl")
