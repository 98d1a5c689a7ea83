"""Render report tables as markdown, CSV, LaTeX or JSON, all from the same cell values.

A table is {"name", "title", "columns": [str], "rows": [[cell]]}; a cell is None (shown
"–"), a string (e.g. "11/20") or a number already rounded by the report stage, so every
format prints exactly the same digits (str(number)).
"""

from __future__ import annotations

import csv
import io
import json
from typing import Any, Sequence

DASH = "–"
FORMATS = ("table", "markdown", "csv", "latex", "json")
EXTENSIONS = {"markdown": "md", "csv": "csv", "latex": "tex", "json": "json"}


def cell(v: Any) -> str:
    """The one text form of a cell, shared by every text format."""
    if v is None:
        return DASH
    if isinstance(v, bool):
        return "yes" if v else "no"
    return str(v)


def to_markdown(tables: Sequence[dict[str, Any]]) -> str:
    out = []
    for t in tables:
        out.append(f"### {t['title']}\n")
        out.append("| " + " | ".join(c.replace("|", "\\|") for c in t["columns"]) + " |")
        out.append("|" + "|".join("---" for _ in t["columns"]) + "|")
        for r in t["rows"]:
            out.append("| " + " | ".join(cell(v).replace("|", "\\|") for v in r) + " |")
        out.append("")
    return "\n".join(out)


def to_csv(tables: Sequence[dict[str, Any]]) -> str:
    """One block per table: a '# title' line, the header, the rows, a blank line."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    for t in tables:
        buf.write(f"# {t['title']}\n")
        w.writerow(t["columns"])
        for r in t["rows"]:
            w.writerow(["" if v is None else cell(v) for v in r])
        buf.write("\n")
    return buf.getvalue()


_TEX = {"\\": r"\textbackslash{}", "&": r"\&", "%": r"\%", "$": r"\$", "#": r"\#", "_": r"\_",
        "{": r"\{", "}": r"\}", "~": r"\textasciitilde{}", "^": r"\textasciicircum{}"}


def tex_escape(s: str) -> str:
    return "".join(_TEX.get(ch, ch) for ch in s)


def to_latex(tables: Sequence[dict[str, Any]]) -> str:
    """booktabs-free tabulars (\\hline, as the paper's tables), one table environment each."""
    out = []
    for t in tables:
        cols = "l" + "c" * (len(t["columns"]) - 1)
        out += [r"\begin{table}[t]", r"\centering", rf"\caption{{{tex_escape(t['title'])}}}",
                rf"\label{{tab:{t['name']}}}", rf"\begin{{tabular}}{{{cols}}}", r"\hline",
                " & ".join(tex_escape(c) for c in t["columns"]) + r" \\ \hline"]
        for r in t["rows"]:
            out.append(" & ".join("-" if v is None else tex_escape(cell(v)) for v in r) + r" \\")
        out += [r"\hline", r"\end{tabular}", r"\end{table}", ""]
    return "\n".join(out)


def to_json(doc: dict[str, Any]) -> str:
    return json.dumps(doc, indent=2, sort_keys=True) + "\n"


COMMENT = {"markdown": ("<!-- ", " -->"), "csv": ("# ", ""), "latex": ("% ", "")}


def render(fmt: str, doc: dict[str, Any]) -> str:
    """The file text of `doc` (the report document: tables plus metadata) in format fmt.

    Text formats start with one comment line naming their origin; the full provenance
    (config, inputs with SHA-256) is in the report.json written beside them.
    """
    tables = doc["tables"]
    if fmt in COMMENT:
        a, b = COMMENT[fmt]
        head = f"{a}rcmact report {doc.get('rcmact_version', '')}: provenance in report.json{b}\n"
        body = {"markdown": to_markdown, "csv": to_csv, "latex": to_latex}[fmt](tables)
        return head + body
    if fmt == "json":
        return to_json(doc)
    raise ValueError(fmt)
