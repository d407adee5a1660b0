"""Rendering a table: a :class:`Table` (a title, column headers, blocks of rows, notes) to
Markdown, LaTeX (booktabs), HTML or plain text. The builders in :mod:`reports.tables` make the
tables; this module only draws them.
"""

from __future__ import annotations

import html as _html
from dataclasses import dataclass, field

FORMATS = ("md", "tex", "html")


@dataclass
class Block:
    title: str
    rows: list[list[str]]
    kind: str = "measured"  # measured | reference | published


@dataclass
class Table:
    name: str
    title: str
    columns: list[str]
    blocks: list[Block]
    notes: list[str] = field(default_factory=list)
    align: str = ""  # one char per column (l/r/c); default: first l, rest r

    def aligns(self) -> str:
        return self.align or ("l" + "r" * (len(self.columns) - 1))


def _md_cell(s: str) -> str:
    return str(s).replace("|", "\\|")


def to_markdown(t: Table) -> str:
    n = len(t.columns)
    sep = {"l": ":---", "r": "---:", "c": ":---:"}
    lines = [f"**{t.title}**", "", "| " + " | ".join(map(_md_cell, t.columns)) + " |",
             "|" + "|".join(sep[a] for a in t.aligns()) + "|"]
    for b in t.blocks:
        lines.append("| " + " | ".join([f"*{_md_cell(b.title)}*"] + [""] * (n - 1)) + " |")
        for r in b.rows:
            lines.append("| " + " | ".join(map(_md_cell, r)) + " |")
    if t.notes:
        lines.append("")
        lines += [f"- {_md_cell(x)}" for x in t.notes]
    return "\n".join(lines) + "\n"


_TEX = {"\\": r"\textbackslash{}", "&": r"\&", "%": r"\%", "$": r"\$", "#": r"\#", "_": r"\_",
        "{": r"\{", "}": r"\}", "~": r"\textasciitilde{}", "^": r"\^{}"}
_TEX_UNICODE = {"±": r"$\pm$", "×": r"$\times$", "†": r"$^\dagger$", "✓": r"\checkmark",
                "→": r"$\rightarrow$"}


_TEX_AFTER = {r"R\^{}2": r"$R^2$", r"z\textasciitilde{}": r"$\tilde{z}$"}


def tex_escape(s: str) -> str:
    out = "".join(_TEX.get(c, c) for c in str(s))
    for k, val in {**_TEX_UNICODE, **_TEX_AFTER}.items():
        out = out.replace(k, val)
    return out


def to_latex(t: Table) -> str:
    n = len(t.columns)
    lines = ["% needs \\usepackage{booktabs} (and amssymb for \\checkmark)",
             "\\begin{table}[t]", "\\centering", "\\small",
             f"\\caption{{{tex_escape(t.title)}}}", f"\\label{{tab:{t.name}}}",
             f"\\begin{{tabular}}{{{t.aligns()}}}", "\\toprule",
             " & ".join(tex_escape(c) for c in t.columns) + " \\\\"]
    for b in t.blocks:
        lines.append("\\midrule")
        lines.append(f"\\multicolumn{{{n}}}{{l}}{{\\textit{{{tex_escape(b.title)}}}}} \\\\")
        for r in b.rows:
            lines.append(" & ".join(tex_escape(c) for c in r) + " \\\\")
    lines += ["\\bottomrule", "\\end{tabular}"]
    if t.notes:
        lines.append("\\par\\smallskip\\footnotesize " + " ".join(tex_escape(x) for x in t.notes))
    lines.append("\\end{table}")
    return "\n".join(lines) + "\n"


def to_html(t: Table) -> str:
    e = _html.escape
    n = len(t.columns)
    cls = {"l": "l", "r": "r", "c": "c"}
    al = t.aligns()
    out = [f'<table class="results" id="table-{e(t.name)}">',
           f"<caption>{e(t.title)}</caption>",
           "<thead><tr>" + "".join(f'<th class="{cls[a]}">{e(c)}</th>'
                                   for c, a in zip(t.columns, al)) + "</tr></thead>"]
    for b in t.blocks:
        out.append(f'<tbody class="{e(b.kind)}">')
        out.append(f'<tr class="block"><th colspan="{n}">{e(b.title)}</th></tr>')
        for r in b.rows:
            out.append("<tr>" + "".join(f'<td class="{cls[a]}">{e(str(c))}</td>'
                                        for c, a in zip(r, al)) + "</tr>")
        out.append("</tbody>")
    out.append("</table>")
    if t.notes:
        out.append('<ul class="notes">' + "".join(f"<li>{e(x)}</li>" for x in t.notes)
                   + "</ul>")
    return "\n".join(out) + "\n"


def to_text(t: Table) -> str:
    """A plain-text table for the terminal: aligned columns, block titles as rules."""
    rows = [r for b in t.blocks for r in b.rows]
    widths = [max([len(str(c)) for c in col] + [1]) for col in zip(t.columns, *rows)]
    al = t.aligns()

    def line(cells) -> str:
        return "  ".join(str(c).rjust(w) if a == "r" else str(c).center(w) if a == "c"
                         else str(c).ljust(w) for c, w, a in zip(cells, widths, al)).rstrip()

    total = sum(widths) + 2 * (len(widths) - 1)
    out = [t.title, line(t.columns), "=" * total]
    for b in t.blocks:
        out.append(f"-- {b.title} " + "-" * max(0, total - len(b.title) - 4))
        out += [line(r) for r in b.rows]
    return "\n".join(out) + "\n"


def render(t: Table, fmt_: str = "md") -> str:
    if fmt_ == "text":
        return to_text(t)
    if fmt_ == "md":
        return to_markdown(t)
    if fmt_ == "tex":
        return to_latex(t)
    if fmt_ == "html":
        return to_html(t)
    raise ValueError(f"unknown table format {fmt_!r}; choose from text, {', '.join(FORMATS)}")
