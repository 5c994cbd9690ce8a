"""The floor under any EMPC cycle on this device: one jit call's round trip, as the closed loop
makes it (a small host array in, a small array back), for a trivial computation, the same
through pinned host memory (the input put there first, or the result written there by the
program, as ``cycle_call.pinned_host`` does on a GPU), and for the cycle's own signature (state
pytree, input vector, key) with no work in it: as ``cycle_call.jit_cycle`` calls it now (four
buffers in, five out, the result pinned) and packed to one uint32 vector in (floats, state and
key data bit-cast into it) and one or two arrays out, which says what each buffer costs.

    python scripts/dispatch_floor.py [--repeats 2000]

Prints medians in microseconds; the cycle's time above these is its device work and its
own dispatch.
"""

from __future__ import annotations

import argparse
import statistics
import time

import jax
import jax.numpy as jnp
import numpy as np

from empc_mj.bench import machine


def median_us(fn, repeats: int) -> float:
    for _ in range(20):
        fn()
    t = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        t.append(time.perf_counter() - t0)
    return 1e6 * statistics.median(t)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--repeats", type=int, default=2000)
    a = p.parse_args(argv)
    x = np.zeros(26, np.float32)                    # qpos, qvel, goal, index: the cycle's input
    dev = jax.device_put(x)
    typed_key, raw_key = jax.random.key(0), jax.random.PRNGKey(0)
    state = (jnp.zeros(4), jnp.zeros(()))
    add = jax.jit(lambda v: v + 1.0)
    # The same through pinned (page-locked) host memory: the input put there on the host and
    # copied in by the program, the result written there by the program.
    pinned = jax.sharding.SingleDeviceSharding(jax.devices()[0], memory_kind="pinned_host")
    on_device = pinned.with_memory_kind("device")
    add_pin_in = jax.jit(lambda v: jax.device_put(v, on_device) + 1.0)
    add_pin_out = jax.jit(lambda v: jax.device_put(v + 1.0, pinned))
    add_pin_both = jax.jit(lambda v: jax.device_put(jax.device_put(v, on_device) + 1.0, pinned))

    def cycle_like(s, v, k):                        # the cycle's signature, no work in it
        if not jnp.issubdtype(k.dtype, jax.dtypes.prng_key):
            k = jax.random.wrap_key_data(k)
        k = jax.random.fold_in(k, v[-1].astype(jnp.uint32))
        out = jnp.concatenate([v[:4] + s[0], v[:1] + s[1], jax.random.normal(k, (1,))])
        return out, (s[0] + 1.0, s[1]), v[:3]
    cycle = jax.jit(cycle_like)
    one_out = jax.jit(lambda s, v, k: cycle_like(s, v, k)[0])

    def cycle_now(s, v, k):                         # as jit_cycle's: 4 buffers in, 5 out
        out, s, pos = cycle_like(s, v, k)
        return out, s, (pos, v[:2])                 # result, new state, two forecast outputs
    pinned_cycle = jax.jit(cycle_now, out_shardings=(pinned, on_device, on_device))

    def packed(u):                                  # one uint32 vector in: floats + key data
        v = jax.lax.bitcast_convert_type(u[:-2], jnp.float32)
        out, _, pos = cycle_like((v[:4], v[4]), v, jax.random.wrap_key_data(u[-2:]))
        return out, jnp.concatenate([pos, v[:2]])   # result, forecast outputs in one array
    packed_one = jax.jit(lambda u: packed(u)[0], out_shardings=pinned)
    packed_two = jax.jit(packed, out_shardings=(pinned, on_device))
    u = np.concatenate([x.view(np.uint32), np.asarray(jax.random.key_data(typed_key))])
    rows = {
        "dispatch only (device array in, no wait)": lambda: add(dev),
        "dispatch + wait (device array in)": lambda: add(dev).block_until_ready(),
        "device_put alone": lambda: jax.device_put(x).block_until_ready(),
        "host array in, host array back": lambda: np.asarray(add(x)),
        "device_put to pinned host alone": lambda: jax.device_put(x, pinned).block_until_ready(),
        "pinned in, host array back": lambda: np.asarray(add_pin_in(jax.device_put(x, pinned))),
        "host array in, pinned back": lambda: np.asarray(add_pin_out(x)),
        "pinned in, pinned back": lambda: np.asarray(add_pin_both(jax.device_put(x, pinned))),
        "cycle signature, typed key, 3 outputs": lambda: np.asarray(cycle(state, x, typed_key)[0]),
        "cycle signature, raw uint32 key": lambda: np.asarray(cycle(state, x, raw_key)[0]),
        "cycle signature, one output": lambda: np.asarray(one_out(state, x, typed_key)),
        "cycle signature, input already on device": lambda: np.asarray(
            cycle(state, dev, typed_key)[0]),
        "cycle signature, 4 in, 5 out, result pinned": lambda: np.asarray(
            pinned_cycle(state, x, typed_key)[0]),
        "one uint32 vector in (state, key inside), result pinned": lambda: np.asarray(
            packed_one(u)),
        "one vector in, result pinned + one device array": lambda: np.asarray(
            packed_two(u)[0]),
    }
    print(f"machine: {machine()}")
    for name, fn in rows.items():
        print(f"{median_us(fn, a.repeats):9.1f} us  {name}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
