"""What a person checks before training: the verifier, the HTML report, shard contact sheets."""
