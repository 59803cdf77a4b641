"""Fleets of role programs.

Fleets: the role programs, supervisord, ``navrl up`` / ``down`` (:mod:`.launch`) and the
checks made before anything starts (:mod:`.preflight`).
"""
