"""The stability table's reading of a run's evaluations."""

from huge.bench.stability import held_from

HEADER = "time/env_steps,time/episodes,eval/success_rate,labels/used\n"


def test_held_from_is_where_every_later_evaluation_passed(tmp_path):
    metrics = tmp_path / "metrics.csv"
    # a lucky pass at 100, failures, then every evaluation passing from 400 (rows without an
    # evaluation are logging rows and do not count)
    metrics.write_text(HEADER + "100,1,0.9,5\n150,2,,5\n200,3,0.0,5\n300,4,0.8,5\n400,5,1.0,5\n500,6,0.9,5\n")
    assert held_from(tmp_path, 0.9) == 400
    metrics.write_text(HEADER + "100,1,1.0,5\n200,2,0.5,5\n")
    assert held_from(tmp_path, 0.9) is None  # the last evaluation failed
    assert held_from(tmp_path / "missing", 0.9) is None
