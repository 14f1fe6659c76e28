"""Benchmark-only operators: an echo for the hop-latency ping-pong (benchmarks/bench_hop_latency.py)."""

from __future__ import annotations

from typing import Any

from sonoflow.messages import Image
from sonoflow.operator import Context, Operator, Yields


class Echo(Operator):
    """Re-emits every image it receives, unchanged (same header, same pixels)."""

    inputs = {"image": Image}
    outputs = {"image": Image}

    def on_input(self, port: str, msg: Any, ctx: Context) -> Yields:
        yield "image", msg
