"""Built-in stream sources (entry points of the ``railrec.sources`` group)."""
