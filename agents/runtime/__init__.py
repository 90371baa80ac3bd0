"""The vehicle process: event loop, inbox, pacing, sender, ego frame closer, session, models, scene logging.

Imports neither ``agents.tools`` nor ``agents.cli`` (tests/agents/test_layout.py holds that).
"""
