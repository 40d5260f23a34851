"""docs/RESULTS.md's generated blocks are what the committed run outputs give (`make results`)."""

from research.results import DOCS, regenerate


def test_every_generated_block_matches_the_committed_outputs():
    assert regenerate(write=False) == []


def test_a_table_edited_by_hand_is_caught(tmp_path):
    text = (DOCS / "RESULTS.md").read_text()
    start = text.index("<!-- results:table1 -->")
    edited = text[:start] + text[start:].replace("| Zero-velocity | ", "| Zero-velocity | 9", 1)
    path = tmp_path / "RESULTS.md"
    path.write_text(edited)
    assert regenerate(path, write=False) == ["table1"]
    regenerate(path, write=True, figures=tmp_path)  # writing restores it
    assert path.read_text() == text
