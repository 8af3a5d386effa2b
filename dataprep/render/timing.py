"""Wall-clock timings per pass, accumulated over views (reported by the CLI and benchmarks)."""
import time
from dataclasses import dataclass, field


@dataclass
class Timings:
    seconds: dict = field(default_factory=dict)   # pass name -> total seconds
    counts: dict = field(default_factory=dict)    # pass name -> number of calls

    def measure(self, name, fn, *args, **kwargs):
        start = time.perf_counter()
        result = fn(*args, **kwargs)
        self.seconds[name] = self.seconds.get(name, 0.0) + time.perf_counter() - start
        self.counts[name] = self.counts.get(name, 0) + 1
        return result

    def per_call(self) -> dict:
        return {name: self.seconds[name] / self.counts[name] for name in self.seconds}
