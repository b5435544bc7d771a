"""benchmarks/navigation_tables.py without training: its resume logic, its intervals, its report of the runs present."""
import dataclasses
import json
from pathlib import Path

import pytest

from tests.benchmark_modules import load_benchmark

DATASET = "navigation/noisy-v1"


tables = load_benchmark("navigation_tables")
BUDGET = tables.Budget("custom", steps=20, eval_freq=10, n_eval_episodes=2, n_final_episodes=3, seeds=(0, 1))


def finished_run(variant, seed: int, success: float, mean_return: float, budget=BUDGET) -> dict:
    """A run's JSON as train_and_evaluate writes it, with made-up scores."""
    spec = tables.run_spec(variant, DATASET, seed, budget)
    n_successes = round(10 * success)
    episodes = {"returns": [mean_return] * 10, "successes": [True] * n_successes + [False] * (10 - n_successes)}
    evaluation = {"success_rate": success, "mean_return": mean_return}
    return {
        "name": tables.run_name(variant, DATASET, seed, budget.name),
        "configuration": variant.label,
        "variant": variant.key,
        **spec,
        "budget": budget.name,
        "spec": spec,
        "selection": {"n_action_samples": 50, "selection_temperature": 1.0},
        "hyperparameters": tables.recorded_arguments(tables.run_arguments(spec)),
        "train_seconds": 2.0,
        "eval_seconds": 1.0,
        "curve": {"gradient_steps": [10, 20], "success_rate": [0.0, success], "mean_return": [-100.0, mean_return]},
        "final": {
            "stochastic": {**evaluation, **episodes},
            "argmax": {"success_rate": 0.0, "mean_return": -150.0, "returns": [-150.0] * 10, "successes": [False] * 10},
        },
        "best_during_training": {"gradient_steps": 20, **evaluation},
        "demonstrations": {
            "success_rate": 0.7, "mean_return": -50.0, "std_return": 20.0, "success_mean_return": -40.0,
            "n_episodes": 200,
        },
    }


def write_run(folder: Path, run: dict) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / run["name"]
    path.write_text(json.dumps(run))
    return path


def test_eta_sweep_reuses_the_single_tables_runs_at_the_same_eta_under_its_own_names(tmp_path, monkeypatch):
    variants = tables.table_variants("eta-sweep", etas=(0.05,))
    assert [(variant.label, variant.arguments) for variant in variants] == [
        ("DiffusionQL, eta = 1 (default)", {"eta": 1.0}),
        ("DiffusionQL, eta = 0.05", {"eta": 0.05}),
        ("EDP, eta = 2 (default)", {"eta": 2.0}),
        ("EDP, eta = 0.05", {"eta": 0.05}),
    ]
    assert tables.run_arguments(tables.run_spec(variants[1], DATASET, 0, BUDGET))["eta"] == 0.05
    single = {variant.key: variant for variant in tables.table_variants("single")}
    single_runs, runs_dir = tmp_path / "single" / "runs", tmp_path / "eta" / "runs"
    # The single table's DiffusionQL trains at the zoo's eta for the dataset (here the class default, 1)...
    write_run(single_runs, finished_run(single["diffusion_ql"], 0, 0.0, -106.0))
    jobs, finished = tables.plan_runs(variants, [DATASET], BUDGET, runs_dir, [single_runs])
    # ... so it is the sweep's eta = 1 run, copied under the sweep's name and labels, its scores unchanged.
    assert [(run["configuration"], run["seed"], run["final"]["stochastic"]["mean_return"]) for run in finished] == [
        ("DiffusionQL, eta = 1 (default)", 0, -106.0)
    ]
    copied = runs_dir / tables.run_name(variants[0], DATASET, 0, BUDGET.name)
    assert json.loads(copied.read_text())["spec"]["arguments"] == {"eta": 1.0}
    assert len(jobs) == len(variants) * len(BUDGET.seeds) - 1
    # The copy resumes as this table's own run (its spec is this row's), and nothing else changed.
    jobs_again, finished_again = tables.plan_runs(variants, [DATASET], BUDGET, runs_dir, [single_runs])
    assert len(finished_again) == 1 and len(jobs_again) == len(jobs)

    # Once the zoo config gives this dataset eta 0.05, the single table's DiffusionQL is the sweep's 0.05 run.
    write_run(runs_dir, finished_run(variants[1], 1, 0.9, -30.0))
    real_run_arguments = tables.run_arguments

    def zoo_with_small_eta(spec):
        arguments = real_run_arguments(spec)
        if spec["algo"] == "diffusion_ql" and "eta" not in spec["arguments"]:
            arguments["eta"] = 0.05
        return arguments

    monkeypatch.setattr(tables, "run_arguments", zoo_with_small_eta)
    jobs, finished = tables.plan_runs([single["diffusion_ql"]], [DATASET], BUDGET, tmp_path / "new", [runs_dir])
    assert [(run["configuration"], run["seed"]) for run in finished] == [("DiffusionQL", 1)]
    assert [job["spec"]["seed"] for job in jobs] == [0]


def test_eta_sweep_tunes_on_one_seed_of_every_dataset_and_names_the_best_eta(tmp_path, monkeypatch):
    args = type("Args", (), {"full": False, "seeds": None, "table": "eta-sweep", "steps": None, "eval_freq": None,
                             "n_eval_episodes": None, "n_final_episodes": None})()
    assert tables.resolve_budget(args).seeds == (0,)
    args.table = "single"
    assert tables.resolve_budget(args).seeds == tables.SEEDS

    variants = tables.table_variants("eta-sweep", etas=(0.05,))
    runs = [
        finished_run(variants[0], 0, 0.2, -100.0), finished_run(variants[1], 0, 0.9, -30.0),
        finished_run(variants[2], 0, 0.9, -40.0), finished_run(variants[3], 0, 0.9, -35.0),
    ]
    cells = tables.summarize(runs, variants, [DATASET])
    choices = {choice["algo"]: choice for choice in tables.eta_choices(cells, variants, [DATASET])}
    assert choices["diffusion_ql"]["best_eta"] == 0.05 and choices["diffusion_ql"]["zoo_eta"] == 1.0
    # A tie on success goes to the better return.
    assert choices["edp"]["best_eta"] == 0.05
    lines = tables.eta_choice_lines(list(choices.values()))
    assert "| DiffusionQL | nav-noisy | 0.05 (1; 2 of 2) | 1 (differs from the sweep's best) |" in lines


def test_resume_skips_finished_runs_reuses_identical_ones_and_refuses_other_settings(tmp_path):
    runs_dir, other_table = tmp_path / "runs", tmp_path / "other" / "runs"
    variants = tables.table_variants("chunk-sweep", chunk_sizes=(1, 4))
    coql_h4 = next(v for v in variants if v.key == tables.COQL.key and v.chunk_size == 4)
    assert coql_h4.n_action_steps == 2
    write_run(runs_dir, finished_run(coql_h4, 0, 1.0, -30.0))
    # The same run finished for another table (another label, same settings) is copied, not trained again.
    idql_h1 = next(v for v in variants if v.key == tables.IDQL.key and v.chunk_size == 1)
    write_run(other_table, finished_run(tables.IDQL, 1, 0.5, -60.0))
    # One with other settings is not.
    write_run(other_table, finished_run(tables.IDQL, 0, 0.5, -60.0, dataclasses.replace(BUDGET, steps=5)))

    jobs, finished = tables.plan_runs(variants, [DATASET], BUDGET, runs_dir, [other_table])
    assert len(jobs) + len(finished) == len(variants) * len(BUDGET.seeds)
    done = {(run["variant"], run["chunk_size"], run["seed"]) for run in finished}
    assert done == {(coql_h4.key, 4, 0), (idql_h1.key, 1, 1)}
    assert (runs_dir / tables.run_name(idql_h1, DATASET, 1, BUDGET.name)).is_file()
    assert {(job["key"], job["spec"]["chunk_size"], job["spec"]["seed"]) for job in jobs}.isdisjoint(done)
    # Seed by seed: every job of seed 0 comes before any of seed 1.
    seeds = [job["spec"]["seed"] for job in jobs]
    assert seeds == sorted(seeds)

    changed = dataclasses.replace(BUDGET, n_final_episodes=7)
    with pytest.raises(SystemExit, match=r"n_final_episodes 3 instead of 7.*--runs-dir"):
        tables.plan_runs(variants, [DATASET], changed, runs_dir)


def test_a_run_trained_with_another_zoo_config_is_neither_resumed_nor_reused(tmp_path):
    """A finished run whose recorded hyperparameters differ from what the zoo config gives today is stale."""
    runs_dir, other_table = tmp_path / "runs", tmp_path / "other" / "runs"
    stale = finished_run(tables.COQL, 0, 1.0, -30.0)
    stale["hyperparameters"] = {**stale["hyperparameters"], "learning_rate": 0.0003}
    write_run(other_table, stale)
    jobs, finished = tables.plan_runs([tables.COQL], [DATASET], BUDGET, runs_dir, [other_table])
    assert not finished and [job["spec"]["seed"] for job in jobs] == [0, 1]

    write_run(runs_dir, stale)
    with pytest.raises(SystemExit, match=r"hyperparameters the zoo config no longer gives \(learning_rate 0.0003"):
        tables.plan_runs([tables.COQL], [DATASET], BUDGET, runs_dir)
    # --report-only on archived runs reports them.
    _, finished = tables.plan_runs([tables.COQL], [DATASET], BUDGET, runs_dir, allow_stale=True)
    assert [run["seed"] for run in finished] == [0]


def test_a_curve_is_flat_unless_its_last_fifth_moved_materially_on_every_resample():
    variant = tables.table_variants("chunked")[0]

    def runs_with(late_success):
        runs = []
        for seed, (before, last) in enumerate(late_success):
            run = finished_run(variant, seed, last, -30.0, budget=BUDGET)
            run["curve"] = {
                "gradient_steps": list(range(1000, 11_000, 1000)),
                "success_rate": [0.0] * 6 + [before, before, last, last],
                "mean_return": [-100.0] * 10,
            }
            runs.append(run)
        return runs

    rising = tables.late_change(runs_with([(0.5, 0.7), (0.4, 0.7), (0.6, 0.8)]), "success_rate")
    assert rising["last_steps"] == [9000, 10000] and rising["before_steps"] == [7000, 8000]
    assert rising["mean"] == pytest.approx(0.7 / 3) and rising["lower"] > 0 and rising["verdict"] == "rising"
    # The interval excludes 0 but the change is below one episode in 20: flat.
    assert tables.late_change(runs_with([(0.5, 0.52), (0.5, 0.53)]), "success_rate")["verdict"] == "flat"
    assert tables.late_change(runs_with([(0.5, 0.8), (0.8, 0.5)]), "success_rate")["verdict"] == "flat"
    assert tables.late_change(runs_with([(0.9, 0.5), (0.8, 0.4)]), "success_rate")["verdict"] == "falling"
    assert tables.late_change([], "success_rate") is None
    # A single seed's drop of 0.4 has no interval: no verdict rather than "flat".
    assert tables.late_change(runs_with([(0.9, 0.5)]), "success_rate")["verdict"] == "one seed, no verdict"


def test_a_flat_verdict_is_qualified_for_the_rows_whose_learning_rate_decays_to_the_end_of_the_run():
    variants = {variant.label: variant for variant in tables.table_variants("single")}
    idql, diffusion_ql = variants["IDQL"], variants["DiffusionQL"]
    runs = [finished_run(idql, 0, 1.0, -26.0), finished_run(diffusion_ql, 0, 1.0, -26.0)]
    assert runs[0]["hyperparameters"]["actor_lr_decay_steps"] == BUDGET.steps
    assert not tables.decays_actor_lr(runs[1])
    # The window starts at 70 % of the run: cos decay leaves 0.5 * (1 + cos(0.7 pi)) = 21 % of the rate.
    caveat = tables.decay_caveat(runs, [idql, diffusion_ql], {"before_steps": [14, 16]})
    assert "(IDQL)" in caveat and "from step 14 on they train at 21% of it or less" in caveat
    assert tables.decay_caveat(runs[1:], [idql, diffusion_ql], {"before_steps": [14, 16]}) == ""


def test_a_longer_budget_is_read_against_the_shorter_budgets_runs_of_the_same_seeds(tmp_path):
    variants = {variant.label: variant for variant in tables.table_variants("single")}
    idql, coql = variants["IDQL"], variants["CoQL"]
    shorter = dataclasses.replace(BUDGET, name="quick", steps=10)
    for seed, success in enumerate([0.2, 0.3, 0.25]):
        write_run(tmp_path, finished_run(idql, seed, success, -100.0, budget=shorter))
    # A shorter run trained with other settings is not the same cell: left out.
    other = finished_run(coql, 0, 0.5, -80.0, budget=shorter)
    other["spec"] = {**other["spec"], "arguments": {"alpha": 3.0}}
    write_run(tmp_path, other)
    budget = dataclasses.replace(BUDGET, seeds=(0, 1, 2, 3))
    found = tables.shorter_budget_runs(tmp_path, [idql, coql], [DATASET], budget, shorter)
    assert sorted((run["variant"], run["seed"]) for run in found) == [(idql.key, seed) for seed in range(3)]

    longer = [finished_run(idql, seed, success, -40.0) for seed, success in enumerate([0.9, 0.8, 1.0, 0.95])]
    longer.append(finished_run(coql, 0, 0.5, -80.0))
    gains = tables.budget_gain(longer, found, [idql, coql], [DATASET])
    cell = gains["IDQL"][DATASET]
    # Seed 3 has no shorter run: the change is over the seeds run at both budgets.
    assert cell["seeds"] == [0, 1, 2]
    success = cell["success_rate"]
    assert success["shorter"] == pytest.approx(0.25) and success["longer"] == pytest.approx(0.9)
    assert success["mean"] == pytest.approx(0.65) and success["lower"] > 0 and success["verdict"] == "higher"
    assert cell["mean_return"]["mean"] == pytest.approx(60.0) and cell["mean_return"]["verdict"] == "higher"
    assert gains["CoQL"][DATASET] is None
    same = [finished_run(idql, seed, 0.5 + 0.1 * seed, -50.0) for seed in range(3)]
    same_before = [finished_run(idql, seed, 0.5 + 0.1 * seed, -50.0, budget=shorter) for seed in range(3)]

    def success_verdict(runs, shorter_runs):
        return tables.budget_gain(runs, shorter_runs, [idql], [DATASET])["IDQL"][DATASET]["success_rate"]["verdict"]

    assert success_verdict(same, same_before) == "level"
    assert success_verdict([finished_run(idql, seed, 0.1, -50.0) for seed in range(3)], found) == "lower"

    lines = tables.budget_gain_table(gains, [idql, coql], [DATASET], "success_rate")
    assert lines[2].startswith("| IDQL | 0.25 → 0.90: +0.65 [+") and lines[2].endswith("] (3) higher |")
    assert lines[3] == f"| CoQL | {tables.MISSING} |"
    output, figure = tmp_path / "single", tmp_path / "figure.png"
    extra = {"workers": 1, "runs_trained_this_invocation": 0, "wall_seconds_this_invocation": 0.0, "failures": []}
    report = tables.write_outputs("single", longer, [idql, coql], [DATASET], budget, output, figure, extra, found)
    assert report["budget_gain"]["shorter_steps"] == 10 and report["budget_gain"]["cells"]["IDQL"] == gains["IDQL"]
    text = output.with_suffix(".md").read_text()
    assert "**Has the quick budget converged?** Final evaluation (each method's protocol) at 10 steps" in text
    assert lines[2] in text
    # The per-dataset table puts a row's every measure side by side, the shorter budget's change among them.
    per_dataset = text[text.index("**nav-noisy at 20 steps**"):].splitlines()[2:6]
    assert per_dataset[0] == (
        "| nav-noisy, 20 steps | seeds | success | return | success, arg-max | return, arg-max "
        "| 10 → 20, success (return) | last fifth |"
    )
    assert per_dataset[2] == "| demonstrations |  | 0.70 | -50.0 ± 20.0 |  |  |  |  |"
    idql_cells = per_dataset[3].split(" | ")
    assert idql_cells[:2] == ["| IDQL", "4"] and idql_cells[2].startswith("0.91 [")
    assert idql_cells[3] == "-40.0 [-40.0, -40.0]" and idql_cells[5] == "-150.0 [-150.0, -150.0]"
    assert idql_cells[6].startswith("0.25 → 0.90: +0.65 [+") and idql_cells[6].endswith(
        "] higher (+60.0 [+60.0, +60.0] higher)"
    )
    assert idql_cells[7] == f"{tables.MISSING} |"
    without = tables.write_outputs("single", longer, [idql], [DATASET], budget, output, figure, extra)
    assert without["budget_gain"] is None
    text = output.with_suffix(".md").read_text()
    assert "Has the quick budget converged" not in text
    header = "| nav-noisy, 20 steps | seeds | success | return | success, arg-max | return, arg-max | last fifth |"
    assert header in text


def test_the_successful_episodes_return_leaves_the_failures_out():
    assert tables.success_return([-26.0, -26.0, -100.0], [True, True, False]) == -26.0
    assert tables.success_return([-100.0, -120.0], [False, False]) is None
    assert tables.success_return([-26.0], None) is None


def test_report_only_tables_from_the_runs_present(tmp_path):
    runs_dir, output, figure = tmp_path / "runs", tmp_path / "chunked", tmp_path / "figure.png"
    variants = {variant.label: variant for variant in tables.table_variants("chunked")}
    idql, coql = variants["IDQL"], variants["CoQL"]
    for seed, (success, mean_return) in enumerate([(1.0, -26.0), (0.8, -40.0)]):
        write_run(runs_dir, finished_run(coql, seed, success, mean_return))
        write_run(runs_dir, finished_run(idql, seed, 0.5, -70.0))
    arguments = ["--table", "chunked", "--datasets", DATASET, "--runs-dir", str(runs_dir), "--output", str(output),
                 "--figure", str(figure), "--steps", "20", "--eval-freq", "10", "--n-eval-episodes", "2",
                 "--n-final-episodes", "3", "--seeds", "0", "1", "--report-only"]
    tables.main(arguments)

    text = output.with_suffix(".md").read_text()
    # The stochastic (protocol) table comes first, then the arg-max one, then the best during training.
    headings = ["**Success rate, final, stochastic", "**Success rate, final, arg-max", "**Success rate, best"]
    assert [text.index(heading) for heading in headings] == sorted(text.index(heading) for heading in headings)
    assert "| demonstrations | 0.70 |" in text and "| demonstrations | -50.0 ± 20.0 |" in text
    assert f"| optimum | {tables.OPTIMAL_RETURN:.1f} |" in text
    assert f"| BC | {tables.MISSING} |" in text
    assert "| CoQL | 0.90 [0.80, 1.00] (2) |" in text
    pair = "| nav-noisy | H = 4, k = 2 | CoQL vs IDQL | success rate |"
    assert pair + " 0.90 [0.80, 1.00] (2) | 0.50 [0.50, 0.50] (2) | 1.00" in text
    fastest = text[text.index("**Return of the successful episodes"):]
    assert "| demonstrations | -40.0 |" in fastest and "| CoQL | -33.0 [-40.0, -26.0] (2) |" in fastest
    report = json.loads(output.with_suffix(".json").read_text())
    # The report covers the table's five seeds besides the two asked for (three of them with no runs here).
    n_seeds = len(tables.SEEDS)
    assert report["runs_finished"] == f"4 of {n_seeds * len(variants)}" and report["runs_trained_this_invocation"] == 0
    assert report["cells"]["CoQL"][DATASET]["comparison_mean_return"]["mean"] == pytest.approx(-150.0)
    # Two evaluations (10, 20): the last fifth of the budget holds one, the fifth before none, so no verdict.
    assert report["cells"]["CoQL"][DATASET]["late_change_success_rate"] is None
    assert figure.stat().st_size > 0


def train_part_of_the_chunked_table(tmp_path, monkeypatch, selection: list[str]) -> tuple[list[dict], Path]:
    """Run the chunked table's command with ``selection`` (``--seeds``, ``--only``) over finished CoQL runs of seeds
    0 and 1, training nothing: the jobs it would have trained, and its report's path without suffix."""
    runs_dir, output = tmp_path / "runs", tmp_path / "chunked"
    variants = {variant.label: variant for variant in tables.table_variants("chunked")}
    for seed in (0, 1):
        write_run(runs_dir, finished_run(variants["CoQL"], seed, 1.0, -26.0))
    trained = []

    def run_jobs(jobs, workers):
        trained.extend(jobs)
        return [], []

    monkeypatch.setattr(tables, "run_jobs", run_jobs)
    tables.main(["--table", "chunked", "--datasets", DATASET, "--runs-dir", str(runs_dir), "--output", str(output),
                 "--figure", str(tmp_path / "figure.png"), "--steps", "20", "--eval-freq", "10",
                 "--n-eval-episodes", "2", "--n-final-episodes", "3", *selection])
    return trained, output


def test_only_trains_the_rows_named_and_reports_the_whole_table(tmp_path, monkeypatch):
    # A rerun of some rows must not overwrite the committed table with those rows alone.
    trained, output = train_part_of_the_chunked_table(tmp_path, monkeypatch, ["--seeds", "0", "1", "--only", "BC"])
    assert [job["label"] for job in trained] == ["BC", "BC"]
    assert "| CoQL | 1.00 [1.00, 1.00] (2) |" in output.with_suffix(".md").read_text()


def test_seeds_train_those_seeds_and_the_report_keeps_the_others(tmp_path, monkeypatch):
    # The README's one-command-per-seed runs must not overwrite the committed table with one seed's runs.
    trained, output = train_part_of_the_chunked_table(tmp_path, monkeypatch, ["--seeds", "2", "--only", "BC"])
    assert [(job["label"], job["spec"]["seed"]) for job in trained] == [("BC", 2)]
    assert "| CoQL | 1.00 [1.00, 1.00] (2) |" in output.with_suffix(".md").read_text()
    assert json.loads(output.with_suffix(".json").read_text())["budget"]["seeds"] == list(tables.SEEDS)


def test_filtered_bc_rows_train_on_the_best_episodes_and_leave_other_specs_unchanged():
    top10, top50 = tables.FILTERED_BC
    assert top10.top_fraction == 0.1 and top50.top_fraction == 0.5
    for table in ("single", "chunked"):
        assert {v.key for v in tables.table_variants(table)} >= {top10.key, top50.key}
    spec = tables.run_spec(top10, DATASET, 0, BUDGET)
    assert spec["top_fraction"] == 0.1 and spec["algo"] == "diffusion_bc"
    # The unfiltered BC row keeps the spec its finished runs were saved with (no filter key at all).
    bc = next(v for v in tables.table_variants("single") if v.label == "DiffusionBC")
    assert "top_fraction" not in tables.run_spec(bc, DATASET, 0, BUDGET)
    assert len({top10.key, top50.key, bc.key}) == 3


def test_the_zoo_entrys_fine_tuning_settings_neither_enter_nor_invalidate_an_offline_run():
    from sb3_coql.common.hyperparameters import load_hyperparameters

    coql = next(variant for variant in tables.table_variants("single") if variant.label == "CoQL")
    _, zoo = load_hyperparameters("coql", tables.ENV_ID, dataset=DATASET)
    assert zoo["online_actor_learning_rate"] == 0.0, "CoQL's navigation entry fine-tunes with the actor frozen"
    arguments = tables.run_arguments(tables.run_spec(coql, DATASET, 0, BUDGET))
    # So the tables' runs trained before the entry had it are not stale: their recorded arguments are these.
    assert "online_actor_learning_rate" not in arguments and arguments["learning_rate"] == zoo["learning_rate"]


def test_stability_report_gives_p_of_improvement_against_the_chunked_reference_of_the_same_budget():
    stability = load_benchmark("navigation_coql_stability")
    reference_label = next(iter(stability.CHUNKED_REFERENCES))

    def run(label, seed, success, mean_return, budget=tables.QUICK):
        final = {"success_rate": success, "mean_return": mean_return}
        record = {"configuration": label, "dataset": DATASET, "seed": seed, "final": {"stochastic": final}}
        return stability.labelled_by_budget({**record, "budget": budget.name, "steps": budget.steps}, label)

    references = [run(reference_label, seed, 0.5, -60.0 - seed) for seed in range(3)]
    # The table's 30k runs collapsed: a 30k variant is compared with them, never with the 10k ones.
    references += [run(reference_label, seed, 0.0, -260.0 - seed, tables.FULL) for seed in range(3)]
    better = [run("better", seed, 0.9, -30.0 - seed) for seed in range(3)]
    full = [run("at 30k", seed, 0.3, -150.0 - seed, tables.FULL) for seed in range(3)]
    single_seed = [run("one seed", 0, 1.0, -25.0)]
    lines = stability.improvement_over_reference([*better, *full, *single_seed], references)
    rows = [line for line in lines if line.startswith(("| better", "| at 30k"))]
    assert rows == [
        "| better | nav-noisy | 1.00 [1.00, 1.00] | 1.00 [1.00, 1.00] |",
        "| at 30k, 30k steps | nav-noisy | 1.00 [1.00, 1.00] | 1.00 [1.00, 1.00] |",
    ]
    # One seed has no interval: no row rather than a P without one.
    assert not any(line.startswith("| one seed") for line in lines)
    summary = stability.summary([*references, *full])
    assert [line.split(" |")[0] for line in summary[2:]] == [
        f"| {reference_label}",
        f"| {reference_label}, 30k steps",
        "| at 30k, 30k steps",
    ]


def test_coql_weights_table_compares_forward_weights_with_the_papers_coql_and_idql(tmp_path):
    variants = tables.table_variants("coql-weights")
    forward = next(variant for variant in variants if variant.arguments == {"weighted_action": "forward"})
    pairs = [(first.label, second.label) for first, second in tables.comparison_pairs(variants)]
    assert pairs == [("CoQL", "IDQL"), ("CoQL, forward weights", "IDQL"), ("CoQL, forward weights", "CoQL")]
    runs = [
        finished_run(forward, 0, 1.0, -30.0), finished_run(forward, 1, 0.9, -35.0),
        finished_run(tables.COQL, 0, 0.2, -130.0), finished_run(tables.COQL, 1, 0.1, -140.0),
    ]
    rows = {(row["first"], row["second"]): row for row in tables.compare(runs, variants, [DATASET])}
    better = rows[("CoQL, forward weights", "CoQL")]["success_rate"]
    assert better["p_first_better"]["mean"] == pytest.approx(1.0) and better["seeds"] == [2, 2]
    assert rows[("CoQL", "IDQL")]["success_rate"] is None
    lines = tables.comparison_lines(list(rows.values()))
    expected = "| nav-noisy | H = 1, k = 1 | CoQL, forward weights vs CoQL | success rate | 0.95"
    assert any(line.startswith(expected) for line in lines)


def test_a_v2_dataset_runs_in_its_own_env_version_with_the_v1_datasets_settings():
    assert tables.navigation_env_id("navigation/opt-v1") == tables.ENV_ID == "sb3_coql/Navigation-v0"
    assert tables.navigation_env_id("navigation/opt-v2") == "sb3_coql/Navigation-v1"
    for variant in tables.table_variants("single"):
        for name in ("opt", "noisy", "slow", "slow-noisy"):
            v1, v2 = (tables.run_spec(variant, f"navigation/{name}-{version}", 0, BUDGET) for version in ("v1", "v2"))
            # Every configuration trains alike on both versions (per-dataset etas included): only the env differs.
            assert tables.run_arguments(v1) == tables.run_arguments(v2), (variant.label, name)
    assert tables.evaluation_envs_text(["navigation/opt-v1", "navigation/noisy-v1"]) == "`sb3_coql/Navigation-v0`"
    assert tables.evaluation_envs_text(["navigation/opt-v1", "navigation/opt-v2"]) == (
        "`sb3_coql/Navigation-v0` (navigation/opt-v1), `sb3_coql/Navigation-v1` (navigation/opt-v2)"
    )


def test_a_diagnosis_that_keeps_its_model_trains_the_tables_run_exactly(tmp_path):
    # benchmarks/navigation_opt_failures.py studies the tables' models by training them again: keeping the model
    # must not change the run (same curve, same final episodes).
    from sb3_coql import DiffusionBC

    variant = tables.Variant("BC", "diffusion_bc", chunk_size=4, n_action_steps=2)
    spec = tables.run_spec(variant, "navigation/opt-v2", 0, BUDGET)
    job = {"spec": spec, "label": "BC", "key": variant.key, "budget": BUDGET.name, "device": "cpu"}
    plain = tables.train_and_evaluate({**job, "path": str(tmp_path / "plain.json")})
    assert plain["selection"] == {"arg-max": tables.DENSEST_RULE, "n_action_samples": 50}
    model_path = tmp_path / "model.zip"
    kept = tables.train_and_evaluate({**job, "path": str(tmp_path / "kept.json"), "model_path": str(model_path)})
    assert kept["final"] == plain["final"] and kept["curve"]["mean_return"] == plain["curve"]["mean_return"]
    model = DiffusionBC.load(model_path, device="cpu")
    assert (model.chunk_size, model.n_action_steps) == (4, 2)


def test_iql_is_evaluated_and_reported_by_its_own_protocol_its_gaussians_mean(tmp_path, monkeypatch):
    # IQL's evaluation acts with temperature 0.0 (its mean): its curve and its protocol column must too, and a sample
    # of its Gaussian is its comparison column; every other row keeps the paper's stochastic selection.
    variants = {variant.label: variant for variant in tables.table_variants("single")}
    iql, idql = variants["IQL"], variants["IDQL"]
    spec = tables.run_spec(iql, "navigation/opt-v2", 0, BUDGET)
    assert spec["deterministic"] is True and "deterministic" not in tables.run_spec(idql, DATASET, 0, BUDGET)
    curve_selection = []

    class RecordingCurveCallback(tables.CurveCallback):
        def __init__(self, *args, **kwargs):
            super().__init__(*args, **kwargs)
            curve_selection.append(self.deterministic)

    monkeypatch.setattr(tables, "CurveCallback", RecordingCurveCallback)
    job = {"spec": spec, "label": "IQL", "key": iql.key, "budget": BUDGET.name, "device": "cpu"}
    run = tables.train_and_evaluate({**job, "path": str(tmp_path / "iql.json")})
    assert curve_selection == [True] and run["protocol"] == "argmax"
    assert run["final"]["argmax"]["deterministic"] and not run["final"]["stochastic"]["deterministic"]
    assert tables.protocol_final(run) is run["final"]["argmax"]
    assert tables.comparison_final(run) is run["final"]["stochastic"]

    # Read back in a report: the protocol column holds the mean's score, the comparison column the sample's.
    mean_run = finished_run(iql, 0, 0.4, -90.0)
    mean_run["protocol"] = "argmax"
    mean_run["final"]["argmax"] = {"success_rate": 1.0, "mean_return": -30.0, "returns": [-30.0] * 10,
                                   "successes": [True] * 10}
    older = finished_run(idql, 0, 0.8, -40.0)
    assert "protocol" not in older and tables.protocol_final(older) is older["final"]["stochastic"]
    cells = tables.summarize([mean_run, older], [iql, idql], [DATASET])
    assert cells["IQL"][DATASET]["protocol_success_rate"]["mean"] == 1.0
    assert cells["IQL"][DATASET]["comparison_success_rate"]["mean"] == 0.4
    assert cells["IQL"][DATASET]["protocol_success_mean_return"]["mean"] == -30.0
    assert cells["IDQL"][DATASET]["protocol_success_rate"]["mean"] == 0.8


def test_diffusion_bc_runs_record_their_arg_max_rule_and_older_runs_say_theirs():
    bc = tables.Variant("BC", "diffusion_bc")
    densest = {"arg-max": tables.DENSEST_RULE, "n_action_samples": 50}
    lines = tables.selection_lines([{"variant": bc.key, "selection": densest}], [bc])
    assert lines == ["- BC: arg-max the densest of its samples, n_action_samples 50"]
    older = tables.selection_lines([{"variant": bc.key, "selection": {}}], [bc])
    assert older == [f"- BC: {tables.NO_SELECTION['diffusion_bc']}"] and "one sample" in older[0]
    iql = tables.Variant("IQL", "iql")
    assert tables.selection_lines([{"variant": iql.key, "selection": {}}], [iql]) == [
        "- IQL: no candidates to choose from"
    ]


def test_opt_failure_rules_and_report_count_failed_episodes_and_failure_free_seeds(tmp_path):
    import gymnasium as gym

    from sb3_coql import IDQL, DiffusionBC

    failures = load_benchmark("navigation_opt_failures")
    env = gym.make("sb3_coql/Navigation-v1")
    chunked_critic = IDQL("MlpPolicy", env, dataset="navigation/opt-v2", chunk_size=4, n_action_steps=2)
    single_bc = DiffusionBC("MlpPolicy", env, dataset="navigation/opt-v2")
    chunked_bc = DiffusionBC("MlpPolicy", env, dataset="navigation/opt-v2", chunk_size=4, n_action_steps=2)
    assert [rule.name for rule in failures.execution_rules(chunked_critic.policy)] == [
        "table's rule", "whole chunks (k = 4)", "coherent 0.25", "arg-max", "densest 0.5", "densest 0.5, arg-max",
        "one sample (the actor alone)",
    ]
    assert [rule[3:] for rule in failures.execution_rules(chunked_critic.policy)[-4:]] == [
        (True, 1.0, None), (False, 0.5, None), (True, 0.5, None), (False, 1.0, 1),
    ]
    assert [rule[1:4] for rule in failures.execution_rules(chunked_bc.policy)] == [
        (2, 1.0, False), (4, 1.0, False), (2, 1.0, True),
    ]
    assert failures.execution_rules(single_bc.policy) == [
        ("table's rule", 1, 1.0, False, 1.0, None), ("densest of 50 samples", 1, 1.0, True, 1.0, None),
    ]
    assert failures.model_name("chunked", "CoQL", failures.BUDGETS["full"]) == "CoQL, chunked, 30k steps"
    assert failures.model_name("single", "IDQL", failures.BUDGETS["quick"]) == "IDQL, single"

    def row(seed, n_failures, with_switch):
        return {
            "dataset": "navigation/opt-v2", "model": "BC, chunked", "rule": "table's rule", "seed": seed,
            "n_episodes": 100, "reproduced": True,
            "failures": n_failures, "failures_with_a_mode_switch": with_switch, "successes_with_a_mode_switch": 1,
            "failures_with_a_hesitant_start": n_failures, "successes_with_a_hesitant_start": 0,
            "share_hitting_wall_between_slits": n_failures / 100, "mode_switches_per_episode": 0.1,
            "failures_at_the_time_limit": 0,
            "mean_return": -25.0 - 0.88 * n_failures,
        }

    # Two invocations (one per core) each add their rows to what the other wrote.
    output = tmp_path / "opt_failures"
    failures.write_rows(output, [row(0, 0, 0), row(1, 2, 2)], 100, echo=False)
    written = failures.write_rows(output, [row(2, 0, 0), {**row(1, 2, 2), "failures": 3}], 100, echo=False)
    assert [(item["seed"], item["failures"]) for item in written] == [(0, 0), (2, 0), (1, 3)]
    assert json.loads(output.with_suffix(".json").read_text())["rows"] == written

    lines = failures.report([row(0, 0, 0), row(1, 2, 2), row(2, 0, 0)], 100)
    line = next(line for line in lines if line.startswith("| nav-opt | BC, chunked"))
    cells = [cell.strip() for cell in line.strip("|").split("|")][1:]
    assert cells[2:4] == ["3", "3 of 3"]
    assert cells[4].startswith("0.007 [") and cells[4].endswith("(2 of 300)")
    assert cells[5:11] == ["0, 2, 0", "2", "2 of 2", "0 of 2", "2 of 2 / 3 of 298", "2 of 2 / 0 of 298"]
    # A row played before the time limit was counted leaves that cell empty rather than 0.
    older = {key: value for key, value in row(3, 1, 1).items() if key != "failures_at_the_time_limit"}
    line = next(line for line in failures.report([older], 100) if line.startswith("| nav-opt | BC, chunked"))
    assert [cell.strip() for cell in line.strip("|").split("|")][9] == "\u2013"


def test_the_actor_alone_rule_plays_one_candidate_and_restores_the_policy():
    import gymnasium as gym

    from sb3_coql import CoQL

    failures = load_benchmark("navigation_opt_failures")
    env = gym.make("sb3_coql/Navigation-v1")
    model = CoQL("MlpPolicy", env, dataset="navigation/opt-v2", chunk_size=4, n_action_steps=2, seed=0)
    alone = next(rule for rule in failures.execution_rules(model.policy) if rule.n_action_samples == 1)
    sampled = []
    original = model.policy.select_action

    def counting(features, candidates, deterministic, generator):
        sampled.append(candidates.shape[1])
        return original(features, candidates, deterministic, generator)

    model.policy.select_action = counting
    played = failures.play(model, alone, 2, seed=0)
    # No candidates to rank: nothing recorded about the chosen chunk against the others.
    assert set(sampled) == {1} and played["mean_abs_y_chosen"] is None
    assert model.policy.n_action_samples == 50


def test_actor_fit_measures_the_denoiser_on_fixed_windows_and_leaves_the_sampling_alone():
    import gymnasium as gym
    import numpy as np

    from sb3_coql import DiffusionBC

    failures = load_benchmark("navigation_opt_failures")
    env = gym.make("sb3_coql/Navigation-v1")

    def model():
        return DiffusionBC("MlpPolicy", env, dataset="navigation/opt-v2", chunk_size=4, n_action_steps=2, seed=3)

    measured, untouched = model(), model()
    before = failures.actor_fit(measured, "navigation/opt-v2")
    assert sorted(before) == list(range(1, measured.policy.n_diffusion_steps + 1))
    assert failures.actor_fit(measured, "navigation/opt-v2") == before  # the same windows, t and noise
    observation, _ = env.reset(seed=0)
    assert np.array_equal(measured.predict(observation)[0], untouched.predict(observation)[0])
    # Cloning the data lowers the error on the data's windows: the measure reads the fit.
    after = failures.actor_fit(measured.learn(300), "navigation/opt-v2")
    assert np.mean(list(after.values())) < np.mean(list(before.values()))

    rows = [
        {"dataset": "navigation/opt-v2", "model": "BC, chunked", "seed": seed,
         "actor_denoising_error": {"1": 0.2 + seed / 10, "2": 0.05}}
        for seed in (0, 1)
    ]
    table = failures.actor_fit_table([*rows, {**rows[0], "seed": 2, "actor_denoising_error": None}])
    assert table[-1] == "| nav-opt | BC, chunked | 2 | 0.250 | 0.050 |"
