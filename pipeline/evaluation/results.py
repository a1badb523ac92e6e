"""The README's headline results: the default pipeline's evaluation table, with where it came from, rendered
between two marker lines so that the rest of the page stays as written (`python -m stages.results`)."""

from __future__ import annotations

BEGIN, END = "<!-- results:begin -->", "<!-- results:end -->"


def between_markers(page: str, body: str, source: str = "README.md") -> str:
    """`page` with everything between the BEGIN and END lines replaced by `body`."""
    if page.count(BEGIN) != 1 or page.count(END) != 1 or page.index(BEGIN) > page.index(END):
        raise ValueError(f"{source}: expected one '{BEGIN}' line followed by one '{END}' line")
    head, rest = page.split(BEGIN, 1)
    _, tail = rest.split(END, 1)
    return f"{head}{BEGIN}\n{body.strip()}\n{END}{tail}"


def headline(table: str, samples: int, data_hash: str, checkpoint: str, commit: str) -> str:
    """The evaluation stage's table.md under one line saying what produced it."""
    return (f"The default `make repro` (highway-env scenes, the `tiny` model, params.yaml as committed): "
            f"{samples} test scenes of data `{data_hash[:12]}`, checkpoint `{checkpoint}`, code at `{commit}`. "
            f"PDMS and sub-scores ×100, as NAVSIM reports them; rendered from `outputs/evaluate/table.md` by "
            f"`make results`.\n\n{table.strip()}\n")
