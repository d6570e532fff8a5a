"""Benchmarks for ``make bench``; each ``bench_*.py`` module defines ``run() -> str``.

``run`` returns one Markdown section (a heading, a table, a sentence on what the numbers
mean). Each compares against a baseline measured in the same run and reports the ratio, since
absolute times drift on shared machines. Times are medians of several runs.
"""
