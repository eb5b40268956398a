"""The notebooks in notebooks/ are stored clean, run, and show what their text claims.

Three levels, so that CI (which installs only the ``test`` extra) still runs the code:

* structure: each ``.ipynb`` is nbformat v4 JSON with no stored outputs (plain ``json``);
* in-process: the code cells are executed in order in one namespace, matplotlib forced to the Agg
  backend (or absent), with the cell tagged ``parameters`` overridden by a smaller round budget
  (papermill's convention) so that it stays cheap; assertions read the namespace;
* kernel: full execution with nbclient (the ``notebook`` extra), assertions on the ``SUMMARY`` JSON
  line that the last cell prints.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

NOTEBOOKS = Path(__file__).resolve().parent.parent / "notebooks"
NAMES = ("compare_methods.ipynb", "localizability.ipynb", "noise.ipynb", "localizability_of_your_graph.ipynb")
#: Replaces the ``parameters`` cell in the in-process run: 1200 rounds instead of 8000 on the 100-node
#: network (ADMM and Chebyshev then stop at the budget; the direct methods and the ODE are unaffected).
CHEAP = {"compare_methods.ipynb": "ROUND_BUDGET = 1200\nAGREE = 1e-6\nLEVEL = 1e-3",
         # one draw of a 30-node network per setting (about 20 s): enough to see the gap and the bound
         "noise.ipynb": "N = 30\nFACTORS = [0.1, 1.0, 10.0]\nKINDS = ['relative_position', 'distance', 'bearing', "
                        "'angle', 'ratio', 'mixed']\nDRAWS = 1"}
AGREE = 1e-6


def _load(name: str) -> dict:
    return json.loads((NOTEBOOKS / name).read_text(encoding="utf-8"))


def _source(cell: dict) -> str:
    src = cell["source"]
    return src if isinstance(src, str) else "".join(src)


# ------------------------------------------------------------------ structure
@pytest.mark.parametrize("name", NAMES)
def test_notebook_is_nbformat4_without_outputs(name):
    nb = _load(name)
    assert nb["nbformat"] == 4 and nb["nbformat_minor"] >= 4
    assert nb["metadata"]["kernelspec"]["language"] == "python"
    kinds = [c["cell_type"] for c in nb["cells"]]
    assert set(kinds) <= {"code", "markdown", "raw"} and kinds.count("code") >= 5 and kinds[0] == "markdown"
    for k, cell in enumerate(nb["cells"]):
        assert isinstance(cell["metadata"], dict) and _source(cell).strip(), f"cell {k}: empty or malformed"
        if cell["cell_type"] == "code":
            assert cell["outputs"] == [] and cell["execution_count"] is None, f"cell {k}: outputs not stripped"
    ids = [c.get("id") for c in nb["cells"]]
    assert None not in ids and len(set(ids)) == len(ids)
    try:
        import nbformat
    except ImportError:
        return
    nbformat.validate(nbformat.reads(json.dumps(nb), as_version=4))


# ------------------------------------------------------------------ in-process execution
def _exec_cells(name: str, monkeypatch) -> dict:
    """Run the code cells in one namespace from notebooks/ (as Jupyter would), plots to Agg."""
    try:
        import matplotlib

        matplotlib.use("Agg", force=True)
        import matplotlib.pyplot as plt

        monkeypatch.setattr(plt, "show", lambda *a, **k: plt.close("all"))
    except ImportError:
        pass  # the notebooks print their tables only
    monkeypatch.chdir(NOTEBOOKS)
    ns: dict = {"__name__": "__main__"}
    for k, cell in enumerate(_load(name)["cells"]):
        if cell["cell_type"] != "code":
            continue
        tags = cell["metadata"].get("tags", [])
        code = CHEAP[name] if "parameters" in tags and name in CHEAP else _source(cell)
        exec(compile(code, f"{name}[cell {k}]", "exec"), ns)  # noqa: S102 -- our own notebook
    return ns


@pytest.mark.slow
def test_compare_methods_in_process(monkeypatch, capsys):
    ns = _exec_cells("compare_methods.ipynb", monkeypatch)
    out = capsys.readouterr().out
    fig2 = ns["summary"]["chen2022_fig2"]
    assert len(fig2) == 11 and all(d <= AGREE for d in fig2.values()), fig2
    assert "chen2022_fig2: not within 1e-06: none" in out
    res = ns["fig2_results"]
    steps = {name: int(ns["to_level"](res[name])) for name in
             ("gradient, best step", "aperiodic (37), T = 0.1", "aperiodic (43), k_c = 17, T = 0.01",
              "partial (44), T = 0.1")}
    # chen2022 Table I's order: (43) fastest, (44) slower than (37); best step between (43) and (37)
    assert steps["aperiodic (43), k_c = 17, T = 0.01"] < steps["gradient, best step"] \
        < steps["aperiodic (37), T = 0.1"] < steps["partial (44), T = 0.1"]
    # same figures as benchmarks/RESULTS.md (gradient laws section), which counts the same way
    assert steps == pytest.approx({"gradient, best step": 1589, "aperiodic (37), T = 0.1": 2382,
                                   "aperiodic (43), k_c = 17, T = 0.01": 1400, "partial (44), T = 0.1": 2633},
                                  rel=0.01)
    for name in ("aperiodic (37), T = 0.1", "aperiodic (43), k_c = 17, T = 0.01"):
        info = res[name].info
        assert not info["lemma5"]["holds"] and info["rho_cycle"] < 1  # converges although Lemma 5 fails
    # beside chen2022 Table I: 6 link uses per step for (37) and (43), 3 on average for (44)'s two patterns
    t1 = ns["table1"]
    for name, per_step in (("aperiodic (37), T = 0.1", 6), ("aperiodic (43), k_c = 17, T = 0.01", 6),
                           ("partial (44), T = 0.1", 3)):
        assert t1[name]["link_uses"] / t1[name]["steps"] == pytest.approx(per_step, rel=0.01), name
        assert t1[name]["steps"] == steps[name]
    # the continuous law reaches 1e-3 of its initial error near t = 360 s (paper: "within 300 s")
    assert 300 < float(ns["to_level"](res["continuous (33), k = 1"]).split()[2]) < 420
    assert [how[:2] for how in res["sequential (Algorithm 4)"].info["order"]] == [(3, 1), (4, 1), (6, 1), (5, 2)]

    rnd = ns["summary"]["random_mixed_100"]
    for name in ("closed form", "CVXPY (clarabel)", "continuous (33), k = 1, BDF"):
        assert rnd[name] <= AGREE, (name, rnd[name])
    assert "diverges" in ns["rnd_results"]["aperiodic (37), paper's T = 0.1"]  # refused, not run
    assert np.isnan(rnd["sequential (Algorithm 4)"]) and ns["rnd_results"]["sequential (Algorithm 4)"].info[
        "n_localized"] == 0
    for name in ("ADMM", "gradient, best step"):  # the overridden budget (+ the anchors' setup round)
        assert ns["rnd_results"][name].info["rounds"] == 1201 and ns["rnd_results"][name].status == "max_iterations"
    assert "SUMMARY " in out


# one random realization of the Fig. 5 graph without the edge 8-17 lands near a special position: the
# notebook shows (and explains) the borderline warning; here it is expected noise
@pytest.mark.filterwarnings("ignore:rank decision of M_ff is borderline")
def test_localizability_in_process(monkeypatch, capsys):
    ns = _exec_cells("localizability.ipynb", monkeypatch)
    _check_localizability_results(ns["results"])
    assert "SUMMARY " in capsys.readouterr().out


def _check_localizability_results(r: dict) -> None:
    assert r["fig5"] is True
    a4 = r["no_anchor4"]
    assert (a4["nullity"], a4["unlocalizable"], a4["located"], a4["affine_dimension"]) == (3, 23, [5], 2)
    cut = r["no_8_17"]
    assert cut["unlocalizable"] == [17] and cut["degree_nodes"] == [17]
    assert {int(k): v for k, v in cut["freedom"].items()} == {17: 3}
    assert r["no_1_9"]["unlocalizable"] == list(range(6, 28)) and r["no_1_9"]["nullity"] == 3
    assert r["special"] == [5]
    gen = {k: tuple(v) for k, v in r["generic"].items()}
    for seed in (0, 1, 2):
        assert gen[f"fig5/{seed}"] == (True, 1.0, [])
        assert gen[f"no_8_17/{seed}"] == (False, 1.0, [17])
        assert gen[f"no_1_9/{seed}"] == (False, 1.0, list(range(5, 28)))
    assert r["fig4"] == {"localizable": True, "rigid": True, "nullity": 7}
    a5 = r["fig4_a5"]
    assert a5["localizable"] and not a5["rigid"]
    assert (a5["nullity"], a5["rank"], a5["expected_rank"]) == (8, 16, 17) and a5["error"] < 1e-9


def _check_noise_results(summary: dict) -> None:
    ratio, gap = summary["ratio_refined_crb"], summary["linear_over_refined"]
    assert set(ratio) == {"relative_position", "distance", "bearing", "angle", "ratio", "mixed"}
    assert all(0.5 < r < 2.0 for r in ratio.values()), ratio  # one draw scatters about the bound
    assert all(g > 1.0 for g in gap.values()), gap  # the refinement beats the linear estimate everywhere
    assert min(gap[k] for k in ("distance", "bearing", "angle", "ratio")) > 3  # by a lot for Case 2.2
    assert summary["c0_holds"] and summary["c0_checks"] == 3


def test_noise_in_process(monkeypatch, capsys):
    ns = _exec_cells("noise.ipynb", monkeypatch)
    out = capsys.readouterr().out
    _check_noise_results(ns["SUMMARY"])
    rows = ns["rows"]
    for kind in ns["KINDS"]:  # every estimate scales with the noise (first order): x100 over the range
        for m in ("refined", "crb"):
            assert 50 < rows[kind, 10.0][m] / rows[kind, 0.1][m] < 200, (kind, m)
    assert "SUMMARY " in out


def _check_your_graph(summary: dict) -> None:
    assert summary["unlocalizable"] == ["n1", "n2"] and summary["anchors_placed"]
    assert summary["free_by_measurements"] == []  # the records determine what the constraints cannot
    assert set(summary["working_fixes"]) == {"edge n1-n12 added", "edge n1-n3 added"}
    assert summary["fixes"]["n2 made an anchor"] == ["n1"]  # an anchor at n2 fixes n2 only


def test_localizability_of_your_graph_in_process(monkeypatch, capsys):
    ns = _exec_cells("localizability_of_your_graph.ipynb", monkeypatch)
    _check_your_graph(ns["SUMMARY"])
    assert "SUMMARY " in capsys.readouterr().out


# ------------------------------------------------------------------ kernel execution
@pytest.fixture(scope="module")
def executed():
    """Each notebook executed once in a Jupyter kernel: name -> the SUMMARY document it printed."""
    nbformat = pytest.importorskip("nbformat", reason="nbformat is in the 'notebook' extra, not 'test'")
    nbclient = pytest.importorskip("nbclient", reason="nbclient is in the 'notebook' extra, not 'test'")
    pytest.importorskip("ipykernel", reason="a Python kernel (ipykernel, from the 'notebook' extra) is needed")
    done = {}
    for name in NAMES:
        nb = nbformat.read(NOTEBOOKS / name, as_version=4)
        client = nbclient.NotebookClient(nb, timeout=300, kernel_name="python3",
                                         resources={"metadata": {"path": str(NOTEBOOKS)}})
        client.execute()
        text = "".join(o.get("text", "") for c in nb.cells if c.cell_type == "code" for o in c.outputs
                       if o.output_type == "stream")
        errors = [o for c in nb.cells if c.cell_type == "code" for o in c.outputs if o.output_type == "error"]
        assert not errors
        line = [ln for ln in text.splitlines() if ln.startswith("SUMMARY ")]
        assert len(line) == 1, f"{name}: no SUMMARY line"
        done[name] = (json.loads(line[0][len("SUMMARY "):]), text)
    return done


@pytest.mark.slow
def test_compare_methods_in_kernel(executed):
    summary, text = executed["compare_methods.ipynb"]
    assert all(d <= AGREE for d in summary["chen2022_fig2"].values())
    rnd = summary["random_mixed_100"]
    # with the full budget of 8000 rounds ADMM (about 7600) and Chebyshev (about 3700) converge too
    for name in ("closed form", "CVXPY (clarabel)", "ADMM", "Chebyshev", "continuous (33), k = 1, BDF"):
        assert rnd[name] <= AGREE, (name, rnd[name])
    # the first-order sampled laws would need about 8e4 rounds (kappa about 6e3): far off at 8000
    assert rnd["gradient, best step"] > 1 and [k for k in rnd if k.startswith("aperiodic")] != []
    assert all(rnd[k] > 1 for k in rnd if k.startswith("aperiodic"))
    assert rnd["sequential (Algorithm 4)"] is None
    assert "refused -- the sampling schedule diverges" in text
    assert "random_mixed_100: agree with the closed form to 1e-06: closed form, CVXPY (clarabel), ADMM, Chebyshev" \
        in text


@pytest.mark.slow
def test_noise_in_kernel(executed):
    summary, _ = executed["noise.ipynb"]
    _check_noise_results(summary)
    assert summary["draws"] == 2


def test_localizability_of_your_graph_in_kernel(executed):
    _check_your_graph(executed["localizability_of_your_graph.ipynb"][0])


def test_localizability_in_kernel(executed):
    summary, text = executed["localizability.ipynb"]
    _check_localizability_results(summary)
    assert "located only thanks to the geometry (without 1-9): [5]" in text
