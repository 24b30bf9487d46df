"""Recording and analysis: the MCAP recorder, replay, recovery of cut recordings, and the run summary.
"""
