"""Operator and developer tools: rig cmd / echo / top / view, generated docs, the fuzz and fault
campaigns, and the discovery client they share.
"""
