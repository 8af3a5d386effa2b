"""pipeline: what spans both packages, above them both: the end-to-end demo and the `dataprep`
command that carries it (dataprep's stages plus `demo`)."""
