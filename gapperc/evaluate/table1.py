"""``gapperc evaluate``'s folder: the trials run (:mod:`gapperc.evaluate.trials`) and written as
``trials.csv``, ``summary.json``, ``table.md`` and ``report.html``
(:mod:`gapperc.evaluate.trial_report`), and read back."""
from __future__ import annotations

from dataclasses import asdict, fields
from pathlib import Path

from gapperc.evaluate.trial_report import report_html
from gapperc.evaluate.trials import EvalConfig, Trial, check_inputs, run_trials, summarise, table_md
from gapperc.parallel import Backend


def write_evaluation(cfg: EvalConfig, out: Path, *, workers: int = 1, backend: Backend | None = None,
                     overwrite: bool = False, progress=None) -> dict:
    """Run the trials and write ``out``/ ``trials.csv``, ``summary.json``, ``table.md`` and
    ``report.html``, whole or not at all. Returns the summary."""
    import csv
    import io

    from gapperc.files import atomic_output, claim_output, write_json

    claim_output(out, inputs=[*cfg.worlds.split(","), cfg.gap_policy, cfg.selector], overwrite=overwrite,
                 folder=True, what="evaluation folder")
    inputs = check_inputs(cfg)
    rows, traces = run_trials(cfg, inputs, workers=workers, backend=backend, progress=progress)
    summary = summarise(rows, cfg)
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=[f.name for f in fields(Trial)], lineterminator="\n")
    writer.writeheader()
    for r in rows:
        writer.writerow(asdict(r))
    with atomic_output(out, folder=True) as tmp:
        (tmp / "trials.csv").write_text(buf.getvalue())
        write_json(tmp / "summary.json", summary)
        (tmp / "table.md").write_text(table_md(summary))
        (tmp / "report.html").write_text(report_html(summary, rows, traces, inputs.worlds))
    return summary


def read_trials(path: Path) -> list[Trial]:
    """``trials.csv`` back as Trial rows (types restored)."""
    import csv

    types = {f.name: f.type for f in fields(Trial)}
    conv = {"int": int, "float": float, "bool": lambda v: v == "True", "str": str}
    with open(path, newline="") as f:
        return [Trial(**{k: conv[types[k]](v) for k, v in row.items()}) for row in csv.DictReader(f)]
