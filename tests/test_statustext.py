"""Chunked STATUSTEXT: split and joined again, over the wire."""

from __future__ import annotations

import pytest

from autopilot.wire.mavlink import new_mav
from autopilot.wire.statustext import StatusTextAssembler, split


@pytest.mark.parametrize("text", ["short", "x" * 50, "y" * 100, "target refused: x = 12 m at the target is outside "
                                  "|x| <= 10 m"])
def test_split_then_join_over_the_wire_gives_the_text_back(text: str) -> None:
    mav, parser = new_mav(1, 1), new_mav(255, 190)
    joined = StatusTextAssembler()
    out = []
    for chunk, text_id, seq in split(text, 7):
        (msg,) = parser.parse_buffer(mav.statustext_encode(6, chunk, text_id, seq).pack(mav))
        done = joined.add(1, 1, msg.text, msg.id, msg.chunk_seq)
        if done is not None:
            out.append(done)
    assert out == [text]


def test_a_lost_chunk_drops_the_text_rather_than_garbling_it() -> None:
    joined = StatusTextAssembler()
    chunks = split("a" * 120, 3)
    assert joined.add(1, 1, chunks[0][0].decode(), 3, 0) is None
    assert joined.add(1, 1, chunks[2][0].decode(), 3, 2) is None  # chunk 1 lost
    assert joined.add(1, 1, "fresh", 0, 0) == "fresh"
