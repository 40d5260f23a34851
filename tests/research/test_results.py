"""docs/RESULTS.md's generated blocks are what the committed run outputs give (`make results`)."""

from research.results import BLOCK, DOCS, regenerate


def test_every_generated_block_matches_the_committed_outputs():
    assert regenerate(write=False) == []


def test_a_table_edited_by_hand_is_caught(tmp_path):
    """On a page of Table I's block alone (every block is checked above)."""
    text = next(m[0] for m in BLOCK.finditer((DOCS / "RESULTS.md").read_text()) if m["name"] == "table1")
    path = tmp_path / "RESULTS.md"
    path.write_text(text.replace("| Zero-velocity | ", "| Zero-velocity | 9", 1))
    assert regenerate(path, write=False) == ["table1"]
    regenerate(path, write=True, figures=tmp_path)  # writing restores it
    assert path.read_text() == text
