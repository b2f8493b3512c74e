"""Every command's --help reads whole: its description is one or two complete sentences (it ends with a full
stop, it is not a docstring's first line cut mid-sentence), and so is every robot subcommand's."""

import contextlib
import importlib
import io

import pytest

COMMANDS = [
    ("gralb_jax.train", []), ("gralb_jax.eval", []), ("gralb_jax.render", []),
    ("gralb_jax.robot.__main__", []), *(("gralb_jax.robot.__main__", [c]) for c in ("sim", "collect", "bridge", "evaluate")),
    *((f"experiments.{m}", []) for m in ("reproduce", "figures", "ablate", "model_check", "study", "per_part",
                                          "summarize", "merge", "gpu_plan", "shift_study")),
    *((f"benchmarks.{m}", []) for m in ("run", "cpu_threads", "fused_sweep", "jobs", "latency", "model_free",
                                         "obs_pass", "oracle_planner", "precision", "profile", "scaling", "seed_batch",
                                         "compile_cost")),
]


def _help(module: str, sub: list[str]) -> str:
    out = io.StringIO()
    with contextlib.redirect_stdout(out), pytest.raises(SystemExit) as e:
        importlib.import_module(module).main([*sub, "--help"])
    assert e.value.code == 0, (module, sub)
    return out.getvalue()


def description(text: str) -> str:
    """The paragraph argparse prints after the usage lines."""
    paragraphs = [p for p in text.split("\n\n") if p.strip()]
    assert len(paragraphs) >= 2 and paragraphs[0].startswith("usage:"), text[:300]
    return " ".join(paragraphs[1].split())


@pytest.mark.parametrize("module,sub", COMMANDS, ids=[" ".join([m, *s]) for m, s in COMMANDS])
def test_every_help_description_is_whole_sentences(module, sub):
    text = description(_help(module, sub))
    assert not text.startswith(("options:", "positional arguments:")), f"{module} {sub}: no description"
    assert text.endswith("."), f"{module} {sub}: {text!r}"
    assert text[0].isupper() or text[0] in "`'\"", f"{module} {sub}: {text!r}"
