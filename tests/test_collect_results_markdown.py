"""scripts/collect_results.py --markdown: Table II from a fixture of run directories (rows in the paper's order,
intervals checked by hand), written into the marked region of each Markdown file and nowhere else."""

import json
import os

import pytest
import yaml
from test_collect_results import TRACKER, load_script

START = 1_700_000_000  # the file time a fixture run starts at


def make_run(path, task, seed, overrides, amota, minutes, script=None, amotp=0.5, ids=10, recall=0.8):
    """A run directory as train.py (test metrics under test/) or eval.py (data.split=synth_test: metrics at the
    top) writes it, its files spanning `minutes`; `script` writes .hydra/hydra.yaml's config_name."""
    (path / ".hydra").mkdir(parents=True)
    training = script != "eval"
    config = {"task_name": task, "seed": seed, "tracker": TRACKER,
              "data": {"split": "synth_val" if training else "synth_test", "test_split": "synth_test"}}
    (path / ".hydra" / "config.yaml").write_text(yaml.safe_dump(config))
    (path / ".hydra" / "overrides.yaml").write_text(yaml.safe_dump(overrides))
    if script is not None:
        (path / ".hydra" / "hydra.yaml").write_text(yaml.safe_dump({"hydra": {"job": {"config_name": script}}}))
    metrics = {"amota": amota, "amotp": amotp, "ids": ids, "recall": recall}
    if training:
        (path / "metrics_summary.json").write_text(json.dumps({**metrics, "amota": 0.5}))  # validation
        (path / "test").mkdir()
        last = path / "test" / "metrics_summary.json"
    else:
        last = path / "metrics_summary.json"
    last.write_text(json.dumps(metrics))
    for file in path.rglob("*"):
        if file.is_file():
            os.utime(file, (START, START))
    os.utime(last, (START + 60 * minutes, START + 60 * minutes))
    return path


@pytest.fixture()
def runs(tmp_path):
    root = tmp_path / "outputs"
    heldout = "data=synthetic_heldout"
    made = [make_run(root / f"nebp_plus_heldout/{seed}", "nebp_plus_heldout", seed,
                     ["experiment=nebp_plus_heldout", heldout, f"seed={seed}"], amota, 30, script="train",
                     amotp=0.4 + 0.1 * seed, ids=seed)
            for seed, amota in enumerate([0.93, 0.94, 0.96])]
    made += [make_run(root / "nebp_plus_nobev/0", "nebp_plus_nobev", 0,  # a task outside the paper's rows
                      ["experiment=nebp_plus_nobev", heldout, "model.networks.inputs=[shape,heat]", "seed=0"],
                      0.905, 3)]
    made += [make_run(root / f"ablation_false_alarm_only/{seed}", "ablation_false_alarm_only", seed,
                      ["experiment=ablation_false_alarm_only", heldout, f"seed={seed}", "hydra.run.dir=x"], amota, 12)
             for seed, amota in enumerate([0.91, 0.92])]  # no hydra.yaml: test metrics make it a training run
    made += [make_run(root / "nebp/0", "nebp", 0, ["experiment=nebp", heldout, "seed=0"], 0.89, 45, script="train")]
    made += [make_run(root / "bp/0", "bp", 0, ["experiment=bp", heldout, "data.split=synth_test"], 0.90, 6,
                      script="eval", amotp=0.6, ids=12, recall=0.75)]
    return made


# By hand: BP 0.90 pairs with every seed. nebp_plus_heldout 0.93, 0.94, 0.96: mean 0.943333, sd 0.0152753,
# t(0.975, 2) * sd / sqrt(3) = 0.0379460; differences 0.03, 0.04, 0.06: mean 0.043333, the same half width.
# ablation 0.91, 0.92: mean 0.915, sd 0.00707107, t(0.975, 1) = 12.7062 -> half width 0.0635310.
# wall-hours: 3 x 30 min, 1 x 3 min, 2 x 12 min, 1 x 45 min, 1 x 6 min.
EXPECTED = """\
| row | run | seeds | AMOTA per seed | AMOTA [95 % CI] | vs BP [95 % CI] | AMOTP | IDS | recall | wall-hours |
|---|---|---|---|---|---|---|---|---|---|
| BP | `bp data=synthetic_heldout` | 0 | 0.9000 | 0.9000 | - | 0.600 | 12.0 | 0.750 | 0.10 |
| NEBP | `nebp data=synthetic_heldout` | 0 | 0.8900 | 0.8900 | -0.0100 | 0.500 | 10.0 | 0.800 | 0.75 |
| NEBP+, only false-alarm rejection | `ablation_false_alarm_only data=synthetic_heldout` | 0,1 | 0.9100, 0.9200 \
| 0.9150 [0.8515, 0.9785] | +0.0150 [-0.0485, +0.0785] | 0.500 | 10.0 | 0.800 | 0.40 |
| NEBP+ | `nebp_plus_heldout data=synthetic_heldout` | 0,1,2 | 0.9300, 0.9400, 0.9600 | 0.9433 [0.9054, 0.9813] \
| +0.0433 [+0.0054, +0.0813] | 0.500 | 1.0 | 0.800 | 1.50 |
| nebp_plus_nobev | `nebp_plus_nobev data=synthetic_heldout,model.networks.inputs=[shape,heat]` | 0 | 0.9050 | 0.9050 \
| +0.0050 | 0.500 | 10.0 | 0.800 | 0.05 |

Split `synth_test`; written by `scripts/collect_results.py --markdown` from the run directories. AMOTA and its \
difference to BP (paired: the same split, seed and tracker settings): the mean over seeds and its 95 % t interval. \
AMOTP, IDS, recall: means over seeds. wall-hours: the sum over the row's runs of each run's wall time (the span of \
its run directory's file times).

```bash
python eval.py experiment=bp data=synthetic_heldout data.split=synth_test
python train.py experiment=nebp data=synthetic_heldout seed=0
python train.py -m experiment=ablation_false_alarm_only data=synthetic_heldout seed=0,1
python train.py -m experiment=nebp_plus_heldout data=synthetic_heldout seed=0,1,2
python train.py experiment=nebp_plus_nobev data=synthetic_heldout 'model.networks.inputs=[shape,heat]' seed=0
```"""

BEFORE = "# Results\r\n\nSome text, kept as it is: ä ✓  \n\n<!-- table:table2-gaussian -->\n| old | table |\n"
AFTER = "<!-- /table -->\n\nMore text.\n<!-- table:other -->\nkept\n<!-- /table -->\n"


def test_table_ii_rows_in_the_papers_order_with_intervals_and_commands(runs):
    collect = load_script()
    rows = collect.table_rows([collect.load_run(r, "test") for r in runs])
    assert collect.format_table_ii(rows) == EXPECTED


def test_markdown_replaces_only_the_marked_region_of_each_file(runs, tmp_path, capsys):
    collect = load_script()
    results, readme = tmp_path / "results.md", tmp_path / "README.md"
    results.write_bytes((BEFORE + "| a | b |\n" + AFTER).encode())
    readme.write_bytes(("Intro\n" + BEFORE.split("\n\n", 2)[2] + AFTER).encode())
    printed = collect.main(["--markdown", str(results), str(readme), "--table", "table2-gaussian", *map(str, runs)])
    assert printed == EXPECTED and EXPECTED in capsys.readouterr().out
    region = f"<!-- table:table2-gaussian -->\n{EXPECTED}\n"
    assert results.read_bytes() == (BEFORE.split("<!-- table:")[0] + region + AFTER).encode()
    assert readme.read_bytes() == ("Intro\n" + region + AFTER).encode()
    assert not [p for p in tmp_path.iterdir() if p.name.endswith(".tmp")]
    # written again from the same runs: the same bytes; --command replaces the recorded commands
    collect.main(["--markdown", str(results), "--table", "table2-gaussian", *map(str, runs)])
    assert results.read_bytes() == (BEFORE.split("<!-- table:")[0] + region + AFTER).encode()
    collect.main(["--markdown", str(readme), "--table", "table2-gaussian", "--command", "bash make_table2.sh",
                  *map(str, runs)])
    assert readme.read_text().split("```bash\n")[1].startswith("bash make_table2.sh\n```\n<!-- /table -->")


@pytest.mark.parametrize("text,problem", [
    ("# Results\n<!-- table:other -->\n<!-- /table -->\n", "no marker `<!-- table:table2-gaussian -->`"),
    ("<!-- table:table2-gaussian -->\n| old |\n", "no `<!-- /table -->` after the marker"),
    ("<!-- table:table2-gaussian -->\n<!-- /table -->\n" * 2, "the marker `<!-- table:table2-gaussian -->` occurs 2"),
])
def test_a_missing_marker_is_one_error_line_and_no_file_is_written(runs, tmp_path, capsys, text, problem):
    collect = load_script()
    good, bad = tmp_path / "good.md", tmp_path / "bad.md"
    good.write_bytes((BEFORE + AFTER).encode())
    bad.write_bytes(text.encode())
    with pytest.raises(SystemExit) as exit_info:
        collect.main(["--markdown", str(good), str(bad), "--table", "table2-gaussian", *map(str, runs)])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 1 and err[0].startswith(f"Error: {bad}: {problem}")
    assert good.read_bytes() == (BEFORE + AFTER).encode() and bad.read_bytes() == text.encode()  # neither written
