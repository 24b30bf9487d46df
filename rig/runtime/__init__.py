"""The node runtime: what a service's node is, its two executors, the lockstep clock master, the
transport, link shaping, input validation and admission, and the real-time process settings.
"""
