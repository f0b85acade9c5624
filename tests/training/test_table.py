from training.table import markdown_table


def test_markdown_rows_and_runs_without_the_distinct_metric():
    base = {"success_rate": 0.97, "decision_accuracy": 0.97561, "wall_time_s": 484.2, "mean_sps": 523.4,
            "labels_spent": 1000}
    table = markdown_table({"frozenlake-4x4": {"CERL": {**base, "distinct_decision_accuracy": 0.971},
                                               "BC": {**base, "mean_sps": None}}})
    lines = table.splitlines()
    assert lines[0].count("|") == lines[1].count("|") == 9
    assert lines[2] == "| frozenlake-4x4 | CERL | 97.0 | 97.56 | 97.10 | 484 | 523 | 1000 |"
    assert lines[3] == "| frozenlake-4x4 | BC | 97.0 | 97.56 | - | 484 | - | 1000 |"
