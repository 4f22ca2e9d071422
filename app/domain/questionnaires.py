"""End-of-session questionnaire blocks, each item stored as a rating with its scale metadata.

Godspeed (Bartneck, Kulić, Croft & Zoghbi, 2009): five-point semantic differentials; the
blocks here are Likeability and Perceived Intelligence, the two the fist-bump evaluation is
most likely to want. A lab adds a block by adding an entry to BLOCKS.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any


@dataclass(frozen=True)
class Item:
    id: str  # stored as Rating.item, e.g. "godspeed_likeability.1"
    left: str  # anchor at scale_min
    right: str  # anchor at scale_max
    # Scored in reverse (scale_max means the negative pole); none of the Godspeed items is.
    reversed: bool = False


@dataclass(frozen=True)
class Block:
    id: str
    title: str
    source: str
    scale_min: int
    scale_max: int
    items: tuple[Item, ...]
    # Bumped whenever an item's wording, order or scale changes, so an export says which text
    # a participant answered.
    version: str = "1"

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def _block(block_id: str, title: str, pairs: list[tuple[str, str]]) -> Block:
    return Block(
        block_id,
        title,
        "Bartneck et al. (2009), Godspeed questionnaire series",
        1,
        5,
        tuple(Item(f"{block_id}.{i}", a, b) for i, (a, b) in enumerate(pairs, start=1)),
    )


BLOCKS: dict[str, Block] = {
    b.id: b
    for b in (
        _block(
            "godspeed_likeability",
            "Please rate your impression of the robot",
            [
                ("Dislike", "Like"),
                ("Unfriendly", "Friendly"),
                ("Unkind", "Kind"),
                ("Unpleasant", "Pleasant"),
                ("Awful", "Nice"),
            ],
        ),
        _block(
            "godspeed_intelligence",
            "Please rate your impression of the robot",
            [
                ("Incompetent", "Competent"),
                ("Ignorant", "Knowledgeable"),
                ("Irresponsible", "Responsible"),
                ("Unintelligent", "Intelligent"),
                ("Foolish", "Sensible"),
            ],
        ),
    )
}


def get_block(block_id: str) -> Block:
    try:
        return BLOCKS[block_id]
    except KeyError:
        raise ValueError(
            f"unknown questionnaire block {block_id!r}; known: {', '.join(BLOCKS)}"
        ) from None


def item(item_id: str) -> tuple[Block, Item]:
    block_id = item_id.rsplit(".", 1)[0]
    block = get_block(block_id)
    for it in block.items:
        if it.id == item_id:
            return block, it
    raise ValueError(f"unknown questionnaire item {item_id!r}")
