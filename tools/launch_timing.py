"""Milliseconds of each of ``reps`` runs of a launch: CUDA events on a GPU, the wall clock on the CPU."""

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
