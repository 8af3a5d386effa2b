"""A render job: its spec, the deterministic plan, the shard worker, the local pool and the executor that resumes."""
