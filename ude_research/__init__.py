"""Research code: data build, training, evaluation and benchmarks. Never shipped in the extension.

Its commands (`ude data`, `ude train`, `ude eval`, `ude bench`) plug into the `ude` command line
through the entry-point group "ude.commands" (pyproject.toml), so the engine never imports it."""
