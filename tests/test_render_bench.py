"""`appliance bench render` runs and prints its figures as one JSON object on the last line."""

import json

from appliance.cli import main


def test_bench_render_json_last_line(capsys):
    rc = main(["bench", "render", "--json", "--views", "2", "--size", "64", "--people", "1", "--cameras", "2",
               "--mesh", "synthetic"])
    assert rc == 0
    last = capsys.readouterr().out.strip().splitlines()[-1]
    figures = json.loads(last)
    assert figures["views_per_second"] > 0 and figures["ms_per_view_median"] > 0
    assert figures["size"] == 64 and figures["people"] == 1
    assert 20000 <= figures["triangles_per_person"] <= 36000


def test_bench_render_rejects_bad_size(capsys):
    assert main(["bench", "render", "--size", "4"]) == 2
    assert "--size" in capsys.readouterr().err
