"""The lab: experiments that run the whole system (``tp-experiment``), live or
offline.

The top floor: it may use every room (it starts the three processes, or runs
the estimators over a simulated trajectory), and nothing imports it.
"""
