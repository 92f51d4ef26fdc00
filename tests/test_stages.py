from unisafe_jax.stages import config_hash, run_stage


def test_stage_is_cached_and_recomputed_on_change(tmp_path):
    calls = []

    def fn(d):
        calls.append(d)
        (d / "x.txt").write_text("hi")
        return {"value": len(calls)}

    r1 = run_stage(tmp_path, "s", {"a": 1}, fn, log=lambda s: None)
    r2 = run_stage(tmp_path, "s", {"a": 1}, fn, log=lambda s: None)
    assert not r1["cached"] and r2["cached"] and len(calls) == 1
    assert r2["summary"] == {"value": 1}
    r3 = run_stage(tmp_path, "s", {"a": 2}, fn, log=lambda s: None)
    assert not r3["cached"] and len(calls) == 2 and r3["summary"] == {"value": 2}


def test_interrupted_stage_is_recomputed(tmp_path):
    def boom(d):
        raise KeyboardInterrupt

    try:
        run_stage(tmp_path, "s", {"a": 1}, boom, log=lambda s: None)
    except KeyboardInterrupt:
        pass
    assert not (tmp_path / "s" / "stage.json").exists()
    r = run_stage(tmp_path, "s", {"a": 1}, lambda d: {"ok": True}, log=lambda s: None)
    assert not r["cached"] and r["summary"] == {"ok": True}


def test_config_hash_is_order_independent():
    assert config_hash({"a": 1, "b": [1, 2]}) == config_hash({"b": [1, 2], "a": 1})
    assert config_hash({"a": 1}) != config_hash({"a": 2})


def test_stage_cache_resumes_an_interrupted_stage_of_the_same_config(tmp_path):
    """StageCache keeps an interrupted stage's directory (its checkpoints) when the configuration is the
    same -- the experiments' training resumes there -- and wipes it when the configuration changed."""
    from unisafe_jax.stages import StageCache

    seen = []

    def make_fn(crash):
        def fn(d):
            seen.append((d / "ckpt").exists())
            (d / "ckpt").write_text("step 5")
            if crash:
                raise KeyboardInterrupt
            return {"ok": True}, "obj"
        return fn

    cache = StageCache(tmp_path, log=lambda s: None)
    try:
        cache._stage("train", {"a": 1}, make_fn(True))
    except KeyboardInterrupt:
        pass
    rec = StageCache(tmp_path, log=lambda s: None)._stage("train", {"a": 1}, make_fn(False))
    assert seen == [False, True] and not rec["cached"]
    try:
        StageCache(tmp_path, log=lambda s: None)._stage("other", {"a": 1}, make_fn(True))
    except KeyboardInterrupt:
        pass
    StageCache(tmp_path, log=lambda s: None)._stage("other", {"a": 2}, make_fn(False))
    assert seen[-1] is False                      # another configuration: started over


def test_a_reading_tool_never_wipes_a_finished_stage_of_another_configuration(tmp_path):
    """on_mismatch="error": a finished stage of another configuration raises, naming what differs,
    and every file of it stays; a missing stage is still computed; "recompute" keeps the old behaviour."""
    import pytest

    from unisafe_jax.stages import StageCache, StageMismatchError, config_differences

    run_stage(tmp_path, "wm", {"steps": 2000, "data": {"n": 140}}, lambda d: (d / "params").write_text("w") and {},
              log=lambda s: None)
    before = {p.name: p.read_bytes() for p in (tmp_path / "wm").iterdir()}
    with pytest.raises(StageMismatchError, match=r"steps: 2000 -> 4000.*data\.n: 140 -> 1050|data\.n: 140 -> 1050.*steps: 2000 -> 4000"):
        run_stage(tmp_path, "wm", {"steps": 4000, "data": {"n": 1050}}, lambda d: {}, log=lambda s: None,
                  on_mismatch="error")
    assert {p.name: p.read_bytes() for p in (tmp_path / "wm").iterdir()} == before
    # the same configuration is reused, a missing stage computed, in the same mode
    assert run_stage(tmp_path, "wm", {"steps": 2000, "data": {"n": 140}}, lambda d: {}, log=lambda s: None,
                     on_mismatch="error")["cached"]
    assert not run_stage(tmp_path, "new", {"a": 1}, lambda d: {}, log=lambda s: None, on_mismatch="error")["cached"]
    # through StageCache (as experiments.exceedance_rates sets it), then the default wipes and recomputes
    cache = StageCache(tmp_path, log=lambda s: None)
    cache.on_mismatch = "error"
    cache._stage("u", {"k": 1}, lambda d: ({}, None))
    with pytest.raises(StageMismatchError, match=r"k: 1 -> 2"):
        cache._stage("u", {"k": 2}, lambda d: ({}, None))
    cache.on_mismatch = "recompute"
    assert not cache._stage("u", {"k": 2}, lambda d: ({}, None))["cached"]
    with pytest.raises(ValueError, match="on_mismatch"):
        run_stage(tmp_path, "x", {}, lambda d: {}, on_mismatch="keep")
    assert config_differences({"a": [1, 2], "b": 1}, {"a": [1, 3], "c": 2}) == [
        "a: [1, 2] -> [1, 3]", "b: 1 -> (absent)", "c: (absent) -> 2"]


def test_a_reading_tool_keeps_an_unfinished_or_unreadable_stage_too(tmp_path):
    """on_mismatch="error" also refuses to wipe an interrupted stage of another configuration (its
    checkpoints) and a stage.json it cannot read; the same-configuration partial stage still resumes."""
    import pytest

    from unisafe_jax.stages import StageMismatchError, config_hash

    d = tmp_path / "wm"
    d.mkdir()
    (d / ".hash").write_text(config_hash({"steps": 2000}) + "\n")
    (d / "ckpt").write_text("step 900")
    with pytest.raises(StageMismatchError, match="unfinished stage of another configuration"):
        run_stage(tmp_path, "wm", {"steps": 4000}, lambda x: {}, log=lambda s: None, resume_partial=True,
                  on_mismatch="error")
    assert (d / "ckpt").read_text() == "step 900"
    seen = []
    run_stage(tmp_path, "wm", {"steps": 2000}, lambda x: seen.append((x / "ckpt").exists()) or {},
              log=lambda s: None, resume_partial=True, on_mismatch="error")
    assert seen == [True]                     # resumed in place, checkpoints kept
    (d / "stage.json").write_text("[1, 2")    # truncated record
    with pytest.raises(StageMismatchError, match="unreadable"):
        run_stage(tmp_path, "wm", {"steps": 2000}, lambda x: {}, log=lambda s: None, on_mismatch="error")
    assert (d / "ckpt").exists()
    (d / "stage.json").write_text("[1, 2]")   # valid JSON, not a record
    with pytest.raises(StageMismatchError, match="unreadable"):
        run_stage(tmp_path, "wm", {"steps": 2000}, lambda x: {}, log=lambda s: None, on_mismatch="error")
    assert not run_stage(tmp_path, "wm", {"steps": 2000}, lambda x: {}, log=lambda s: None)["cached"]  # default: recompute
