"""``python -m app.supervisor > docs/state-table.md``: the state table as the docs show it."""

from app.supervisor.table import table_markdown

print(table_markdown(), end="")
