"""The paper's tables from benchmark results, in Markdown and LaTeX.

Table I (``attacks.json``): FR per suite and attack for each policy. Table II
(``defenses.json``): Original / AF / SARF per suite and attack, the lowest FR of each row in
bold (the defended policies under adaptive attacks). Table IV (``defenses.json``): the SARF
ablations. Cells are FR in percent, ``mean ± std`` over seeds where there are several seeds.
The LaTeX uses booktabs' rules.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

from vlarmor.errors import VlarmorError

CONDITION_NAMES = {
    "clean": "Clean", "random": "Random", "uada": "UADA", "upa": "UPA", "edpa": "EDPA",
    "agsd": "AGSD", "agsd-attn": "AGSD Attn-only", "agsd-sem": "AGSD Disp+Misalign",
    "agsd-physical": "AGSD (physical)", "agsd-transfer": "AGSD (transferred)",
}
DEFENSE_NAMES = {
    "original": "Original", "af": "AF", "sarf": "SARF",
    "sarf-only-pcad": "only L_pcad", "sarf-only-geo": "only L_geo",
    "sarf-without-feat": "w/o L_feat", "sarf-without-pcad": "w/o L_pcad",
    "sarf-without-geo": "w/o L_geo",
}
ABLATIONS = ("sarf-only-pcad", "sarf-only-geo", "sarf-without-feat", "sarf-without-pcad",
             "sarf-without-geo", "sarf")


@dataclass
class Table:
    title: str
    header: list[str]
    rows: list[list[str]]
    bold: set[tuple[int, int]]  # (row, column) cells to set in bold

    def markdown(self) -> str:
        def cell(i: int, j: int, text: str) -> str:
            return f"**{text}**" if (i, j) in self.bold else text

        lines = [f"**{self.title}**", "", "| " + " | ".join(self.header) + " |",
                 "|" + "|".join(" --- " for _ in self.header) + "|"]
        lines += ["| " + " | ".join(cell(i, j, t) for j, t in enumerate(row)) + " |"
                  for i, row in enumerate(self.rows)]
        return "\n".join(lines) + "\n"

    def latex(self) -> str:
        def esc(text: str) -> str:
            return text.replace("±", r"$\pm$").replace("_", r"\_").replace("%", r"\%")

        def cell(i: int, j: int, text: str) -> str:
            return rf"\textbf{{{esc(text)}}}" if (i, j) in self.bold else esc(text)

        lines = [r"\begin{table}[t]", rf"\caption{{{esc(self.title)}}}", r"\centering",
                 r"\begin{tabular}{" + "l" * 2 + "c" * (len(self.header) - 2) + "}",
                 r"\toprule", " & ".join(esc(h) for h in self.header) + r" \\", r"\midrule"]
        lines += [" & ".join(cell(i, j, t) for j, t in enumerate(row)) + r" \\"
                  for i, row in enumerate(self.rows)]
        lines += [r"\bottomrule", r"\end{tabular}", r"\end{table}"]
        return "\n".join(lines) + "\n"


def fr_cell(mean: float | None, std: float | None, seeds: int) -> str:
    if mean is None:
        return "-"
    return f"{100 * mean:.1f}" if seeds < 2 or std is None else (
        f"{100 * mean:.1f} ± {100 * std:.1f}")


def _protocol(result: dict) -> str:
    d = result.get("details", {})
    seeds = d.get("seeds", [])
    return (f"{d.get('episodes_per_task', '?')} episodes per task, {len(seeds)} seed"
            f"{'s' if len(seeds) != 1 else ''}; commit {str(result.get('commit', '?'))[:7]}")


def _suites(fr: dict) -> list[str]:
    found: list[str] = []
    for by_condition in fr.values():
        for by_suite in by_condition.values():
            found += [s for s in by_suite if s not in found]
    suites = [s for s in found if s != "average"]
    return suites + (["average"] if "average" in found and len(suites) > 1 else [])


def _grid(result: dict, columns: list[str], conditions: list[str], title: str,
          bold_lowest: bool) -> Table:
    """Rows: suite x condition; one column per entry of ``columns`` (policies or defenses)."""
    fr, std = result["metrics"]["fr"], result["metrics"].get("fr_std", {})
    seeds = len(result.get("details", {}).get("seeds", []))
    header = ["Suite", "Attack", *[DEFENSE_NAMES.get(c, c) for c in columns]]
    rows, bold = [], set()
    for suite in _suites({c: fr[c] for c in columns}):
        for condition in conditions:
            means = [fr[c].get(condition, {}).get(suite) for c in columns]
            if all(m is None for m in means):
                continue
            stds = [std.get(c, {}).get(condition, {}).get(suite) for c in columns]
            row = [suite, CONDITION_NAMES.get(condition, condition)]
            row += [fr_cell(m, s, seeds) for m, s in zip(means, stds, strict=True)]
            if bold_lowest:
                low = min(m for m in means if m is not None)
                bold |= {(len(rows), 2 + j) for j, m in enumerate(means) if m == low}
            rows.append(row)
    return Table(title, header, rows, bold)


def table_one(result: dict) -> Table:
    fr = result["metrics"]["fr"]
    policies = list(fr)
    conditions = [c for c in CONDITION_NAMES if any(c in fr[p] for p in policies)]
    return _grid(result, policies, conditions,
                 f"Table I: failure rate (%) under patch attacks ({_protocol(result)})", False)


def table_two(result: dict) -> Table:
    fr = result["metrics"]["fr"]
    columns = [c for c in ("original", "af", "sarf") if c in fr]
    conditions = [c for c in CONDITION_NAMES if any(c in fr[d] for d in columns)]
    return _grid(result, columns, conditions,
                 "Table II: failure rate (%) of the original and defended tiny-ar; defenses "
                 f"under attacks re-optimised against them ({_protocol(result)})", True)


def table_four(result: dict) -> Table | None:
    fr, std = result["metrics"]["fr"], result["metrics"].get("fr_std", {})
    seeds = len(result.get("details", {}).get("seeds", []))
    names = [n for n in ABLATIONS if n in fr]
    if names == ["sarf"] or not names:
        return None
    # the conditions the ablations were evaluated under (full SARF has more)
    conditions = [c for c in CONDITION_NAMES if any(c in fr[n] for n in names if n != "sarf")]
    suites = _suites({n: fr[n] for n in names})
    header = ["Suite", "Variant", *[CONDITION_NAMES[c] for c in conditions]]
    rows = [[suite, DEFENSE_NAMES[n] if n != "sarf" else "Full SARF",
             *[fr_cell(fr[n].get(c, {}).get(suite), std.get(n, {}).get(c, {}).get(suite),
                       seeds) for c in conditions]]
            for suite in suites for n in names]
    return Table(f"Table IV: SARF ablations, failure rate (%) ({_protocol(result)})", header,
                 rows, set())


def paper_tables(results: Path, defenses: str = "defenses.json") -> list[Table]:
    """Every table whose result file is in ``results``; ``defenses`` names the file of Tables
    II and IV there (a benchmark run of part of the table records under another name)."""
    tables = []
    for name, makers in (("attacks.json", (table_one,)),
                         (defenses, (table_two, table_four))):
        path = Path(results) / name
        if not path.is_file():
            continue
        try:
            result = json.loads(path.read_text())
            tables += [t for t in (make(result) for make in makers) if t is not None]
        except (json.JSONDecodeError, KeyError, TypeError) as exc:
            raise VlarmorError(f"{path} is not a benchmark result: {exc!r}") from None
    if not tables:
        raise VlarmorError(f"no attacks.json or {defenses} in {results}")
    return tables
