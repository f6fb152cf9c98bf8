"""Continuous streams: sources (plugins), the passage segmenter, the recorder and replay.

The shared vocabulary is in :mod:`railrec.stream.source`: a :class:`Block` of
samples of all channels, a :class:`StreamHeader` describing a stream, and the
:class:`Source` plugin base class that ``railrec record SOURCE`` opens.
"""
