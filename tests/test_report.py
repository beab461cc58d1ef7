"""The rollout report's table: every policy row with its means and how its episodes ended."""

import math

from client.report import COLUMNS, markdown_table, write_report


def row(**kw):
    base = {c[0]: 1.0 for c in COLUMNS}
    base.update(policy="service", episodes=4, contacts=0, holds=2, ends_done=2, ends_stopped=1,
                ends_time_limit=1, ends_lost=0)
    return {**base, **kw}


def test_the_table_shows_end_reasons_beside_the_existing_columns():
    head, _, body = markdown_table([row()]).splitlines()
    names = [c.strip() for c in head.strip("|").split("|")]
    assert names[:3] == ["policy", "episodes", "success"] and "holds" in names
    assert names[-4:] == ["done", "stopped", "time limit", "lost"]
    cells = [c.strip() for c in body.strip("|").split("|")]
    assert cells[-4:] == ["2", "1", "1", "0"] and cells[0] == "service"


def test_a_row_without_end_counts_prints_n_a():
    old = {k: v for k, v in row().items() if not k.startswith("ends_")}
    cells = [c.strip() for c in markdown_table([old]).splitlines()[2].strip("|").split("|")]
    assert cells[-4:] == ["n/a"] * 4


def test_write_report_puts_the_table_in_report_md(tmp_path):
    md = write_report(tmp_path, [row(distance_error_cm=math.nan)], [],
                      {"footprint_radius_m": 0.005})
    text = md.read_text()
    assert "| done | stopped | time limit | lost |" in text and "| n/a |" in text
    assert (tmp_path / "report.json").is_file()
