"""`appliance listen`: a Zenoh client that watches a running appliance's output streams."""

from __future__ import annotations

import json
import threading
import time

import numpy as np

from appliance.bus import keys
from appliance.bus.codec import encode
from appliance.bus.session import BusSettings, free_local_port
from appliance.cli import main
from appliance.service.testing import BusProbe


def test_listen_counts_streams_writes_skeletons_and_survives_bad_messages(tmp_path, capsys):
    settings = BusSettings(rig="lt", endpoint=f"tcp/127.0.0.1:{free_local_port()}")
    out = tmp_path / "skel.jsonl"
    codes = []
    with BusProbe(settings) as probe:                   # the appliance's router
        t = threading.Thread(target=lambda: codes.append(main([
            "listen", "--endpoint", settings.endpoint, "--rig", "lt", "--seconds", "3", "--quiet", "--json",
            "--out", str(out)])))
        t.start()
        time.sleep(1.0)                                  # let the client connect and subscribe
        joints = np.zeros((25, 4))
        joints[:, 3] = 0.9
        for f in range(10):
            body = {"frame": f, "timestamp_ns": time.time_ns(), "people": [{"id": 7, "joints": joints}]}
            probe.put(keys.skeletons("lt"), encode("skeletons", body))
            if f == 4:
                probe.put(keys.skeletons("lt"), b"\x00garbage")
            time.sleep(0.05)
        probe.put(keys.hand_associations("lt"), encode("hand_associations", {"frame": 0, "timestamp_ns": 1, "hands": [
            {"id": 7, "side": "left", "views": []}]}))
        t.join(timeout=30)
    assert codes == [0]
    res = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    sk = res["streams"]["skeletons"]
    assert sk["messages"] == 10 and sk["items_per_message"] == 1.0 and sk["last_frame"] == 9 and sk["fps"] > 5
    assert res["streams"]["hands"]["messages"] == 1 and res["streams"]["smplx"]["messages"] == 0
    assert res["rejected"] == 1
    lines = out.read_text().splitlines()
    assert json.loads(lines[0])["joint_names"][0] == "nose"
    assert [json.loads(x)["frame"] for x in lines[1:]] == list(range(10))


def test_listen_without_an_appliance_says_so(capsys):
    code = main(["listen", "--endpoint", f"tcp/127.0.0.1:{free_local_port()}", "--seconds", "1"])
    assert code == 2
    assert "is the appliance running" in capsys.readouterr().err
