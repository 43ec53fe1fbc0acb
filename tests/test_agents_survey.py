"""The survey writes a report whose numbers agree with the env's info; plots and video exist."""

import json

import pytest

from agents.survey import SurveyConfig, survey


@pytest.fixture(scope="module")
def report_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("survey")
    config = SurveyConfig(
        policy="greedy", detector="oracle", scan_budget=4, seed=0, out=str(out), video=True
    )
    return out, survey(config, show_progress=False)


def test_report_files_exist(report_dir):
    out, _ = report_dir
    for name in ("report.json", "report.md", "curves.png", "damage_map.png", "replay.mp4"):
        assert (out / name).stat().st_size > 0, name
    assert "| damage found |" in (out / "report.md").read_text()


def test_report_numbers_agree_with_the_env(report_dir):
    from inspect_env.env.replay import load_episode, resimulate

    out, report = report_dir
    saved = json.loads((out / "report.json").read_text())
    assert saved["summary"] == report["summary"]
    episode = load_episode(out / report["meta"]["episode_file"])
    _, info, env = resimulate(episode)  # rerun the recorded actions in a fresh env
    s = report["summary"]
    assert s["found_sites"] == info["found_sites"] == len(report["found_sites"])
    assert s["total_sites"] == info["total_sites"]
    assert s["false_alarms"] == info["false_alarms"] == len(report["false_alarms"])
    assert s["detections"] == len(info["detections"]) == len(report["detections"])
    matched = {d["site"] for d in report["detections"] if d["site"] is not None}
    assert matched <= {f["site_id"] for f in report["found_sites"]}
    assert "## Detections" in (out / "report.md").read_text()
    assert s["coverage"] == pytest.approx(info["coverage"])
    assert s["scans_used"] == len(report["scans"]) == len(episode)
    assert s["arm_travel_rad"] == pytest.approx(sum(x["joint_travel"] for x in report["scans"]))
    assert len(report["found_sites"]) + len(report["missed_sites"]) == s["total_sites"]
    assert report["curves"]["found"][-1] == s["found_sites"]
    findable = set(env.unwrapped.findable_sites().tolist())
    assert s["findable_sites"] == len(findable)
    assert {f["site_id"] for f in report["found_sites"]} <= findable
    assert all(m["findable"] == (m["site_id"] in findable) for m in report["missed_sites"])
    env.close()


def test_survey_rejects_bad_options(tmp_path):
    with pytest.raises(ValueError, match="scan_budget"):
        SurveyConfig(scan_budget=0)
    with pytest.raises(ValueError, match="policy"):
        survey(SurveyConfig(policy="nope", detector="oracle", out=str(tmp_path), video=False))
