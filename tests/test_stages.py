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
