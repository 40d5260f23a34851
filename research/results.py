"""docs/RESULTS.md's tables and figures, regenerated from the run outputs committed under docs/
without training anything (`fastadapt results`, `make results`).

A generated block sits between `<!-- results:NAME -->` and `<!-- /results:NAME -->`; the prose
around it is written by hand. `check` reports the blocks whose text differs from what the
committed outputs give, so a table edited by hand or left behind by a new run is caught.
"""

import json
import re
from pathlib import Path

DOCS = Path(__file__).resolve().parent.parent / "docs"
BLOCK = re.compile(r"(<!-- results:(?P<name>[\w-]+) -->\n)(?P<body>.*?)(<!-- /results:(?P=name) -->)", re.S)


def _json(name: str):  # a committed run output under docs/
    return json.loads((DOCS / name).read_text())


def sim_report(figures: Path | None) -> str:
    from research.sim_report import markdown

    return markdown(_json("sim_report.json")) + "\n"


def table1(figures: Path | None) -> str:
    from research.evaluation import markdown

    return markdown(_json("table1_results.json"))


def table1_ours_window(figures: Path | None) -> str:
    from research.evaluation import markdown

    return markdown(_json("table1_ours_window.json"))


def table1_window(figures: Path | None) -> str:
    from research.evaluation import markdown

    return markdown(_json("table1_window.json"))


def data_needs(figures: Path | None) -> str:
    from research.analysis import _needs_markdown, _plot_needs

    res = {m: {k: {int(n): s for n, s in v.items()} for k, v in r.items()} for m, r in _json("data_needs.json").items()}
    if figures:
        _plot_needs(res, figures / "data_needs.png")
    return _needs_markdown(res)


def curves(figures: Path | None) -> str:
    from research import curves as c

    result = c.summarize(DOCS / "curves", write=False, methods=(*c.METHODS, "ours_window", "maml_at_training_rate"))
    if figures:
        c.plot(result, figures / "learning_curves.png")
    return c.markdown(result)


def curves_window(figures: Path | None) -> str:
    from research import curves as c

    methods = (*c.WINDOW, "maml_at_training_rate_window", "ours")
    return c.markdown(c.summarize(DOCS / "curves", write=False, methods=methods, reference="ours_window"))


def sensors(figures: Path | None) -> str:
    from research.sensor_study import markdown

    return markdown(_json("sensors.json"))


def window_choice(figures: Path | None) -> str:
    from research.window_choice import markdown

    return markdown(_json("window_choice.json"))


def embeddings(figures: Path | None) -> str:
    from research.analysis import identification_line, plot_embeddings

    result = _json("embeddings.json")
    if figures:
        plot_embeddings(result, figures / "embeddings_tsne.png")
    return identification_line(result) + ".\n"


def drift(figures: Path | None) -> str:
    from research.drift import markdown

    return markdown(_json("drift.json"))


def drift_one_step(figures: Path | None) -> str:
    from research.drift import markdown

    return markdown(_json("drift_one_step.json"))


def served(figures: Path | None) -> str:
    from research import served as sv

    return sv.markdown(
        sv.cross_validation(DOCS / "served" / "cells"),
        sv.curves(DOCS / "served" / "curves", DOCS / "curves" / "evals", 20000),
        20000,
    )


def horizon(figures: Path | None) -> str:
    from research.horizon.report import markdown

    return markdown(DOCS / "horizon" / "cells" / "exact")


def horizon_device(figures: Path | None) -> str:
    from research.horizon.report import markdown

    return markdown(DOCS / "horizon" / "cells" / "device")


def planned_choice(figures: Path | None) -> str:
    from research.horizon.planned_report import choice_markdown

    return choice_markdown(DOCS / "horizon" / "planned_choice.json")


def _planned(sensors: str):
    def block(figures: Path | None) -> str:
        from research.horizon.planned_report import markdown

        return markdown(DOCS / "horizon" / "cells" / f"planned_{sensors}", DOCS / "horizon" / "cells" / sensors)

    return block


def _online(name: str):
    def block(figures: Path | None) -> str:
        from research.online import markdown

        return markdown(_json(f"online/{name}.json"))

    return block


GENERATORS = {
    "sim-report": sim_report,
    "table1": table1,
    "table1-ours-window": table1_ours_window,
    "table1-window": table1_window,
    "data-needs": data_needs,
    "curves": curves,
    "curves-window": curves_window,
    "sensors": sensors,
    "window-choice": window_choice,
    "embeddings": embeddings,
    "drift": drift,
    "drift-one-step": drift_one_step,
    "served": served,
    "horizon": horizon,
    "horizon-device": horizon_device,
    "planned-choice": planned_choice,
    "planned": _planned("exact"),
    "planned-device": _planned("device"),
    "online-choice": _online("choice"),
    "online-exact": _online("unseen_exact"),
    "online-device": _online("unseen_device"),
    "online-drift": _online("drift"),
}


def regenerate(path: Path = DOCS / "RESULTS.md", write: bool = True, figures: Path = DOCS / "figures") -> list[str]:
    """Rewrite every generated block of `path` and redraw its figures (with `write`); returns the
    names of the blocks whose text differs from what the committed outputs give."""
    text = path.read_text()
    changed = []

    def fill(m: re.Match) -> str:
        name = m["name"]
        if name not in GENERATORS:
            raise ValueError(f"{path}: unknown results block {name!r}; known: {sorted(GENERATORS)}")
        body = GENERATORS[name](figures if write else None)
        if body != m["body"]:
            changed.append(name)
        return m[1] + body + m[4]

    new = BLOCK.sub(fill, text)
    if write and new != text:
        path.write_text(new)
    return changed
