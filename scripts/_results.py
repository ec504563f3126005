"""A benchmark's results in ``results/``: its JSON record and, beside it, the Markdown table made from it.

Shared by the ``scripts/bench_*.py`` family (and the diagnostic scripts that follow the same convention). Both
files are written atomically, so a benchmark killed while writing leaves the previous results whole.
"""
import os


def write_results(out: str, record, md_lines: list[str]) -> None:
    """Write ``record`` to ``out`` (JSON; numpy scalars converted), ``md_lines`` to ``out`` with ``.md`` in place of
    the extension, and print the Markdown. (lira_jax is imported here, after the calling script has set up its
    path and environment.)"""
    from lira_jax.train import write_json_atomic, write_text_atomic

    os.makedirs(os.path.dirname(out) or ".", exist_ok=True)
    write_json_atomic(out, record)
    md = "\n".join(md_lines)
    write_text_atomic(os.path.splitext(out)[0] + ".md", md + "\n")
    print(md)
