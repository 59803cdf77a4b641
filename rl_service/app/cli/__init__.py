"""The ``navrl`` command line.

The ``navrl`` command line: the parser and its handlers (:mod:`.main`) and what is checked
before a command starts (:mod:`.checks`).
"""
