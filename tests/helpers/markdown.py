"""Reading the Markdown the report stage writes."""


def table_rows(markdown: str, title_start: str) -> dict[str, list[str]]:
    """The rows (first cell -> cells) of the Markdown table whose bold title starts with ``title_start``."""
    lines = markdown.splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith(f"**{title_start}"))
    header = next(i for i in range(start, len(lines)) if lines[i].startswith("|"))  # below the title and its notes
    rows = {}
    for line in lines[header + 2:]:
        if not line.startswith("|"):
            break
        cells = [c.strip().strip("*") for c in line.strip("|").split("|")]
        rows[cells[0]] = cells
    return rows
