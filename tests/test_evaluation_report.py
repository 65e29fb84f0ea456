import json

import pytest

from mla_jax.evaluation.report import format_table, summarize_task, wilson_interval, write_report


@pytest.mark.parametrize(
    "k,n,low,high",
    [
        # Values worked by hand from the Wilson score formula with z = 1.96.
        (0, 10, 0.0, 0.2775),
        (5, 10, 0.2366, 0.7634),
        (10, 10, 0.7225, 1.0),
        (81, 100, 0.7222, 0.8749),
    ],
)
def test_wilson_interval_matches_hand_values(k, n, low, high):
    lo, hi = wilson_interval(k, n)
    assert lo == pytest.approx(low, abs=2e-4)
    assert hi == pytest.approx(high, abs=2e-4)


def test_wilson_bounds_are_exact_at_the_extremes():
    assert wilson_interval(0, 3)[0] == 0.0
    assert wilson_interval(7, 7)[1] == 1.0


def test_wilson_rejects_bad_counts():
    with pytest.raises(ValueError, match="trials"):
        wilson_interval(1, 0)
    with pytest.raises(ValueError, match="successes"):
        wilson_interval(4, 3)


def test_summary_recounts_episodes(tmp_path):
    r = summarize_task("press_stamp", [True, False, True, True], [1.0, 0.25, 1.0, 0.9], [30, 60, 41, 35])
    assert (r.episodes, r.successes) == (4, 3)
    assert r.success_rate == 0.75
    assert r.mean_progress == pytest.approx(0.7875)
    assert r.mean_length == pytest.approx(41.5)
    path = write_report(tmp_path / "report.json", [r], {"checkpoint": "x"})
    data = json.loads(path.read_text())
    assert data["tasks"]["press_stamp"]["successes"] == sum(data["tasks"]["press_stamp"]["per_episode_success"])
    assert "press_stamp" in format_table([r])


def test_summary_rejects_mismatched_lengths():
    with pytest.raises(ValueError, match="disagree"):
        summarize_task("t", [True], [1.0, 0.0], [3])


def test_html_report_shows_the_table_each_episode_and_links_the_videos(tmp_path):
    from html.parser import HTMLParser

    from mla_jax.evaluation.report import write_html_report

    res = [summarize_task("press_stamp", [True, False, True, True], [1.0, 0.25, 1.0, 1.0], [60, 120, 70, 65]),
           summarize_task("lift_<fragile>", [False], [0.5], [90])]
    clip = tmp_path / "eval" / "videos" / "press_stamp_00.gif"
    clip.parent.mkdir(parents=True)
    clip.write_bytes(b"GIF89a")
    page = write_html_report(tmp_path / "eval" / "report.html", res, {"checkpoint": "runs/x", "seed": 0},
                             {"press_stamp": [clip]})

    class Collect(HTMLParser):
        def __init__(self):
            super().__init__()
            self.cells, self.imgs, self.eps, self._in_td = [], [], [], False

        def handle_starttag(self, tag, attrs):
            attrs = dict(attrs)
            self._in_td = tag == "td"
            if tag == "img":
                self.imgs.append(attrs["src"])
            if tag == "span" and "ep" in attrs.get("class", ""):
                self.eps.append((attrs["class"], attrs["title"]))

        def handle_data(self, data):
            if self._in_td:
                self.cells.append(data)
                self._in_td = False

    parsed = Collect()
    parsed.feed(page.read_text())
    # 3 of 4: Wilson [0.30, 0.95] (hand value 0.3006, 0.9544); escaped task names survive
    assert parsed.cells[:7] == ["press_stamp", "4", "3", "0.75", "[0.30, 0.95]", "0.81", "78.8"]
    assert parsed.cells[7] == "lift_<fragile>"
    assert [c for c, _ in parsed.eps] == ["ep ok", "ep fail", "ep ok", "ep ok", "ep fail"]
    assert parsed.eps[1][1] == "episode 1: failure, progress 0.25, 120 steps"
    assert parsed.imgs == ["videos/press_stamp_00.gif"]
    assert (page.parent / parsed.imgs[0]).is_file()
