"""The on-disk contract both packages share: the channel schema, EXR examples, tar shards, the manifest, colour transfer and the previews drawn from decoded examples."""
