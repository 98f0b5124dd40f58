"""Timing helpers of the tools: milliseconds of each run of a launch (CUDA events on a GPU, the wall clock on
the CPU), and the best wall time of a replayed graph."""

import time


def launch_times_ms(wp, device, fn, reps: int) -> list[float]:
    """Run ``fn`` once to warm up, then ``reps`` times, timing each run alone."""
    fn()
    wp.synchronize_device(device)
    out = []
    for _ in range(reps):
        if device.is_cuda:
            e0, e1 = wp.Event(device, enable_timing=True), wp.Event(device, enable_timing=True)
            wp.record_event(e0)
            fn()
            wp.record_event(e1)
            wp.synchronize_device(device)
            out.append(wp.get_event_elapsed_time(e0, e1))
        else:
            t0 = time.perf_counter()
            fn()
            wp.synchronize_device(device)
            out.append(1e3 * (time.perf_counter() - t0))
    return out


def best_seconds(wp, device, fn, reps: int, reset=None) -> float:
    """The shortest wall time of ``reps`` runs of ``fn`` (synchronised), ``reset()`` untimed before each."""
    best = float("inf")
    for _ in range(reps):
        if reset:
            reset()
            wp.synchronize_device(device)
        t0 = time.perf_counter()
        fn()
        wp.synchronize_device(device)
        best = min(best, time.perf_counter() - t0)
    return best


def graph_replay(launches, device, steps: int):
    """``warp_rheo.sim.replay_function`` for a tool that times graphs: the replay, warmed up once; an error
    where the device did not capture (a timing of direct launches would pass for a graph's)."""
    import warp as wp

    from warp_rheo.sim import replay_function

    fn, graphed = replay_function(launches, device, steps, use_graph=True)
    if not graphed:
        raise RuntimeError(f"graph capture failed on {device}")
    fn()
    wp.synchronize_device(device)
    return fn
