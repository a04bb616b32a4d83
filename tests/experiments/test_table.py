"""`make table`: the imitation and online tables in the paper's Table 3 / Table 4 layouts."""

import json

from experiments import table


def _online(success, last_steps):
    return {"final_success": success, "eval_episodes": 100,
            "curves": {"step": [1.0, last_steps], "x": "env_steps", "success": [[0.0, s] for s in success],
                       "env_steps": [[1.0, last_steps + d] for d in (-10, 10)][:len(success)]}}


def test_imitation_and_online_rows_in_the_paper_layout_with_its_numbers_below(tmp_path):
    d = tmp_path / "res" / "antmaze-medium-diverse"
    d.mkdir(parents=True)
    for name, succ in (("il_bc", [0.1, 0.3]), ("il_bc_pretrained", [0.2, 0.2]), ("il_bc_opal", [0.5, 0.7]),
                       ("il_bc_opal_variant", [0.9, 0.9])):
        (d / f"{name}.json").write_text(json.dumps({"final_success": succ, "eval_episodes": 100}))
    (d / "sac_opal_dense.json").write_text(json.dumps(_online([0.6, 0.8], 2_550_000)))
    (d / "sac_bc_dense.json").write_text(json.dumps(_online([0.0, 0.0], 2_508_800)))
    (d / "sac_opal_sparse.json").write_text(json.dumps(_online([0.0, 0.2], 2_048_000)))
    md = table.render(str(tmp_path / "res"), with_details=False)
    il = md.split("### Few-shot imitation")[1].split("###")[0]
    assert "| antmaze-medium-diverse | 20.0 +- 10.0 (2) | 20.0 +- 0.0 (2) | 60.0 +- 10.0 (2) |" in il
    assert "| antmaze-medium-diverse (paper) | - | 30.1 | 81.5 |" in il  # the paper's BC is pre-trained
    online = md.split("### Online RL")[1].split("###")[0]
    assert "| antmaze-medium-diverse sparse | - | - | 10.0 +- 10.0 (2) @2.05M |" in online
    assert "| antmaze-medium-diverse dense | - | 0.0 +- 0.0 (2) @2.51M | 70.0 +- 10.0 (2) @2.55M |" in online
    assert "| antmaze-medium-diverse dense (paper) | - | 0.0 | 81.3 |" in online
    other = md.split("### Other experiments")[1]
    assert "il_bc_opal_variant" in other and "| il_bc_opal |" not in other and "sac_opal_dense" not in other


def test_table_json_picks_an_online_cell_and_the_own_file_moves_to_the_last_table(tmp_path):
    d = tmp_path / "res" / "antmaze-medium-diverse"
    d.mkdir(parents=True)
    (d / "sac_opal_dense.json").write_text(json.dumps(_online([0.6, 0.8], 2_040_000)))
    (d / "sac_opal_dense_full.json").write_text(json.dumps(_online([0.7, 0.7], 2_550_000)))
    (d / "table.json").write_text(json.dumps({"columns": {"sac_opal_dense": "sac_opal_dense_full"}}))
    md = table.render(str(tmp_path / "res"), with_details=False)
    online, other = md.split("### Online RL")[1].split("### Other experiments")
    assert "| antmaze-medium-diverse dense | - | - | 70.0 +- 0.0 (2) @2.55M · sac_opal_dense_full.json |" in online
    assert "| sac_opal_dense | 70.0 +- 10.0 (2) |" in other and "| sac_opal_dense_full |" in other


def test_no_imitation_or_online_files_no_such_tables(tmp_path):
    d = tmp_path / "res" / "pointmaze-umaze-diverse"
    d.mkdir(parents=True)
    (d / "cql.json").write_text(json.dumps({"final_success": [0.5]}))
    md = table.render(str(tmp_path / "res"), with_details=False)
    assert "Few-shot imitation" not in md and "Online RL" not in md and "| 50.0 +- 0.0 (1) |" in md


def test_budget_flag_rounds_where_a_run_stopped_to_three_significant_digits_like_the_plots():
    assert table.budget_flag({"updates_done": 161_234, "config": {"num_updates": 1_000_000}}) == " @161k"
    assert table.budget_flag({"updates_done": 1_234_567, "config": {"num_updates": 2_000_000}}) == " @1.23M"
    assert table.budget_flag({"updates_done": 1_000_000, "config": {"num_updates": 1_000_000}}) == ""
