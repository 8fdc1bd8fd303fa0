"""agents/statefile.py: in-place two-slot state, torn writes fall back to the other slot."""

import pytest

from agents import statefile
from agents.statefile import SLOT_BYTES, StateFileError, StateWriter


def test_the_newest_save_is_loaded_and_the_file_stays_two_slots(tmp_path):
    p = tmp_path / "f.state"
    w = StateWriter(p)
    for k in range(5):
        w.save({"step": k, "s": [0.1 * k, 0.2, 0.3]})
    w.close()
    assert statefile.load(p)["step"] == 4
    assert p.stat().st_size == 2 * SLOT_BYTES


def test_a_torn_slot_falls_back_to_the_other_one(tmp_path):
    p = tmp_path / "f.state"
    w = StateWriter(p)
    w.save({"step": 10})  # slot 0
    w.save({"step": 20})  # slot 1
    w.close()
    data = bytearray(p.read_bytes())
    data[SLOT_BYTES + 30] ^= 0xFF  # the newest save torn mid-payload
    p.write_bytes(bytes(data))
    assert statefile.load(p)["step"] == 10


def test_a_restarted_writer_overwrites_the_older_slot(tmp_path):
    p = tmp_path / "f.state"
    w = StateWriter(p)
    w.save({"step": 1})
    w.save({"step": 2})
    w.save({"step": 3})  # slot 0 now newest, slot 1 holds step 2
    w.close()
    w2 = StateWriter(p)  # the restarted process
    w2.save({"step": 4})  # must replace step 2, keep step 3
    data = p.read_bytes()
    w2.close()
    assert statefile._parse(data[:SLOT_BYTES])[1]["step"] == 3
    assert statefile._parse(data[SLOT_BYTES:])[1]["step"] == 4
    assert statefile.load(p)["step"] == 4


def test_missing_file_is_none_and_garbage_is_a_clear_error(tmp_path):
    assert statefile.load(tmp_path / "none.state") is None
    bad = tmp_path / "bad.state"
    bad.write_text('{"step": 3}')  # the old JSON format, or anything else
    with pytest.raises(StateFileError, match="no valid state slot"):
        statefile.load(bad)


def test_an_oversized_document_is_refused_and_the_previous_one_kept(tmp_path):
    p = tmp_path / "f.state"
    w = StateWriter(p)
    w.save({"step": 1})
    with pytest.raises(ValueError, match="exceeds"):
        w.save({"x": "a" * SLOT_BYTES})
    w.close()
    assert statefile.load(p)["step"] == 1
