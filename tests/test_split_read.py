"""A log read on two processes (``read_log(workers=2)``, ``fleet-log --jobs 2``): the link
accounting in a second process, the rest in the reader's; the result is one process's read."""

from __future__ import annotations

import json
from pathlib import Path

import msgpack
import pytest
from conftest import synthetic_lab_log

from fleet.cli import log as cli
from fleet.log import reader
from fleet.log.accounting import LinkAccount
from fleet.log.reader import info_dict, read_log
from fleet.log.recorder import McapRecorder, read_messages

NETWORK = {"downlink": {"delay_ms": 30, "jitter_ms": 20, "loss": 0.05},
           "uplink": {"delay_ms": 30, "jitter_ms": 20, "loss": 0.04}, "seed": 5}


@pytest.fixture(scope="module")
def lossy_log(tmp_path_factory) -> Path:
    return synthetic_lab_log(tmp_path_factory.mktemp("split") / "lossy.mcap", NETWORK, duration_s=8.0,
                             chunk_size=8 * 1024)


@pytest.fixture(scope="module")
def spoilt_log(lossy_log, tmp_path_factory) -> Path:
    """The lossy log again, with payloads that do not decode on every robot kind."""
    contents = read_messages(lossy_log)
    path = tmp_path_factory.mktemp("spoilt") / "spoilt.mcap"
    with McapRecorder(path, config_text=contents.attachments["config.yaml"][1].decode()) as rec:
        for topic, ch in contents.channels.items():
            rec.channel(topic, ch.schema_name, ch.schema)
        spoilt: dict[str, int] = {}
        for k, msg in enumerate(contents.messages):
            data = msg.data
            leaf = msg.topic.rsplit("/", 1)[-1]
            if k % 17 == 0 and "/robot/" in msg.topic:
                data = msgpack.packb({"seq": "not a number"}) if k % 2 else b"\xc1 garbage"
                spoilt[leaf] = spoilt.get(leaf, 0) + 1
            rec.write(msg.topic, data, msg.log_time_s, msg.publish_time_s)
    assert {"cmd", "state", "truth", "link"} <= spoilt.keys()  # both parts' kinds
    return path


def _outcome(log: reader.FleetLog, summarise: bool) -> dict:
    info = info_dict(log)
    tallies = {rid: (t.states, t.truth, t.state_delays.distribution()) for rid, t in log.tallies.items()}
    summary = log.summary() if summarise else None
    return {"info": info, "tallies": tallies, "summary": summary, "undecodable": log.undecodable,
            "channels": log.channel_counts(), "truncated": log.truncated, "error": log.error}


def _refuse_a_read_here(monkeypatch):
    """The second part read in the reader's process fails the test: the second process did it."""
    def read_here(*args):
        raise AssertionError("the second part was read in the reader's process")
    monkeypatch.setattr(reader, "_read_links", read_here)


@pytest.mark.process
@pytest.mark.parametrize("summarise", [True, False], ids=["summary", "info"])
@pytest.mark.parametrize("which", ["lossy", "cut", "spoilt"])
def test_a_split_read_is_one_process_read(lossy_log, spoilt_log, tmp_path, monkeypatch, which, summarise):
    path = {"lossy": lossy_log, "spoilt": spoilt_log}.get(which)
    if which == "cut":
        data = lossy_log.read_bytes()
        path = tmp_path / "cut.mcap"
        path.write_bytes(data[: int(len(data) * 0.55)])
    one = _outcome(read_log(path, keep_messages=False, summarise=summarise), summarise)
    with monkeypatch.context() as m:
        _refuse_a_read_here(m)
        two = read_log(path, keep_messages=False, summarise=summarise, workers=2)
    assert _outcome(two, summarise) == one
    # what the comparison covers: lossy links, states, the run, and the faults of each variant
    robots = one["info"]["robots"]
    assert all(r["commands"]["delivered"] > 0 and r["state_delay_s"] is not None for r in robots.values())
    assert sum(r["commands"]["dropped"] for r in robots.values()) > 0
    assert sum(r["states"]["dropped"] for r in robots.values()) > 0
    assert all(t[0] > 0 for t in one["tallies"].values())
    assert (one["undecodable"] > 0) == (which == "spoilt")
    assert one["truncated"] == (which == "cut")
    if summarise:
        assert 0.8 < one["summary"]["delivery_ratio"] < 1.0


@pytest.mark.process
@pytest.mark.parametrize("helper", ["import sys; sys.exit(3)", "import sys; sys.stdout.write('x')",
                                    "import sys, pickle; sys.stdout.buffer.write(pickle.dumps(7))"],
                         ids=["fails", "garbage", "not-a-part"])
def test_a_second_process_that_fails_is_read_here(lossy_log, monkeypatch, helper):
    one = _outcome(read_log(lossy_log, keep_messages=False), True)
    monkeypatch.setattr(reader, "_LINKS_PART_MAIN", helper)
    assert _outcome(read_log(lossy_log, keep_messages=False, workers=2), True) == one


@pytest.mark.process
def test_a_second_process_that_read_otherwise_is_read_here(lossy_log, monkeypatch):
    """Its scan did not end where this one did (say a file changed under both): not combined."""
    one = _outcome(read_log(lossy_log, keep_messages=False), True)
    calls = []
    real = reader._read_links

    def read_here(path, limit, part):
        calls.append(part)
        return real(path, limit, part)

    monkeypatch.setattr(reader, "_read_links", read_here)
    monkeypatch.setattr(reader, "_LINKS_PART_MAIN",  # the second process stops half way
                        "import sys; sys.path.insert(0, sys.argv[1]); from fleet.log.reader import links_part_main; "
                        "sys.exit(links_part_main([sys.argv[2], str(int(sys.argv[3]) // 2), sys.argv[4]]))")
    assert _outcome(read_log(lossy_log, keep_messages=False, workers=2), True) == one
    assert calls == ["links+tally"]


@pytest.mark.process
@pytest.mark.parametrize("command", ["summary", "info"])
def test_fleet_log_on_one_or_two_processes_prints_the_same(lossy_log, capsys, command):
    outputs = []
    for jobs in ("1", "2"):
        argv = ["--quiet", "--jobs", jobs, command, str(lossy_log)] + (["--json"] if command == "info" else [])
        assert cli.main(argv) == 0
        out, err = capsys.readouterr()
        outputs.append(json.loads(out))
    assert outputs[0] == outputs[1]


def test_an_account_takes_anothers_state_only_unfed():
    fed, other = LinkAccount(1), LinkAccount(1)
    other.on_command(0, 1.0)
    other.on_events([{"t": 1.01, "event": "delayed", "seq": 0, "delay": 0.01}])
    taker = LinkAccount(1)
    taker.adopt(other)
    assert (taker.sent, taker.delivered, taker.commands_logged) == (1, 1, 1)
    fed.on_command(0, 1.0)
    with pytest.raises(ValueError, match="was fed"):
        fed.adopt(other)
    with pytest.raises(ValueError, match="not robot 2"):
        LinkAccount(2).adopt(other)
