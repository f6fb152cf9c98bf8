"""Built-in stream sources (registered in the ``railrec.sources`` entry-point group)."""
