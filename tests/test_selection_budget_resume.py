"""benchmarks/selection_budget.py keeps each finished (run, condition) pair, so an interrupted
benchmark resumes where it stopped; a pair made with another grid is refused."""

import json

import pytest

from benchmarks import selection_budget as sb


def test_finished_pairs_are_kept_and_read_back_and_another_grid_is_refused(tmp_path):
    jobs = str(tmp_path / "jobs")
    job = {"run": "smerl-s0", "method": "smerl", "seed": 0, "condition": "wall", "levels": [],
           "env_steps": 7, "seconds": 1.0}
    sb.save_job(jobs, "results/nav2d_paper", dict(job))
    todo = [("smerl-s0", "wall"), ("smerl-s0", "wall_u")]
    # the same runs directory under another path: the same grid
    (back,) = sb.load_finished_jobs(jobs, "/elsewhere/results/nav2d_paper/", todo)
    assert {k: back[k] for k in job} == job and back["code"]
    path = sb.job_path(jobs, "smerl-s0", "wall")
    saved = json.load(open(path))
    saved["grid"]["budgets"] = [5, 25]
    json.dump(saved, open(path, "w"))
    with pytest.raises(SystemExit, match="was made with another grid"):
        sb.load_finished_jobs(jobs, "results/nav2d_paper", todo)
