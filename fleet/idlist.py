"""Robot id lists on command lines: ``1-50``, ``1,3,5-7`` (``robot-agent --ids``).

:func:`parse_id_list` reads one, :func:`format_id_list` writes the shortest such text for a list
of ids, so a controller spawning grouped agents and the agent agree on the syntax.
"""

from __future__ import annotations

from collections.abc import Sequence

__all__ = ["MAX_IDS", "parse_id_list", "format_id_list"]

#: Most ids one list may name.
MAX_IDS = 100_000


def parse_id_list(text: str) -> tuple[int, ...]:
    """Robot ids from comma-separated items, each ``N`` or an inclusive range ``A-B``.

    Order is kept (ranges expand upwards). Raises ValueError naming the bad item for an empty
    list, a non-positive or non-integer id, a range with ``B < A``, an id given twice, or more
    than :data:`MAX_IDS` ids.
    """
    ids: list[int] = []
    seen: set[int] = set()
    items = [item.strip() for item in text.split(",")]
    if not any(items):
        raise ValueError("expected robot ids such as 1-50 or 1,3,5-7")
    for item in items:
        if not item:
            raise ValueError(f"empty item in {text!r}")
        low, dash, high = item.partition("-")
        try:
            a = int(low)
            b = int(high) if dash else a
        except ValueError:
            raise ValueError(f"{item!r} is not an id or a range A-B of positive integers") from None
        if a <= 0 or b <= 0:
            raise ValueError(f"{item!r}: robot ids are positive integers")
        if b < a:
            raise ValueError(f"{item!r}: a range A-B needs A <= B")
        if len(ids) + (b - a + 1) > MAX_IDS:
            raise ValueError(f"more than {MAX_IDS} ids in {text!r}")
        for rid in range(a, b + 1):
            if rid in seen:
                raise ValueError(f"robot {rid} is listed twice in {text!r}")
            seen.add(rid)
            ids.append(rid)
    return tuple(ids)


def format_id_list(ids: Sequence[int]) -> str:
    """The text :func:`parse_id_list` reads back as ``ids`` (runs of consecutive ids as ranges)."""
    if not ids:
        raise ValueError("no ids")
    parts: list[str] = []
    start = prev = int(ids[0])
    for rid in list(ids[1:]) + [None]:
        if rid is not None and int(rid) == prev + 1:
            prev = int(rid)
            continue
        parts.append(str(start) if start == prev else f"{start}-{prev}")
        if rid is not None:
            start = prev = int(rid)
    return ",".join(parts)
