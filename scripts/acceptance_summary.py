"""Issue 32, item 7: the table over every measured acceptance set (frozen before it was
diagnosed, diagnosed once), judged by today's judge, from the records in docs/acceptance.

    .venv/bin/python scripts/acceptance_summary.py
"""

from tz3d.workflows.acceptance import MEASURED, measured_summary, summary_table

if __name__ == "__main__":
    s = measured_summary()
    print("sets:", ", ".join(f"{m.name} (frozen {m.frozen}{', alone' if m.alone else ''})" for m in MEASURED
                             if m.name in s["sets"]))
    print(summary_table(s))
