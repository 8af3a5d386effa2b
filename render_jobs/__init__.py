"""The bundled render jobs (TOML), installed as package data so that `dataprep demo` finds its job anywhere."""
