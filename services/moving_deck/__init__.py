"""moving-deck: the landing platform's motion z_G(t) (eq 22) and lateral motion, with bounds."""

from services.moving_deck.motion import DeckBounds, DeckMotion, DeckState, Term, VelocitySegment

__all__ = ["DeckBounds", "DeckMotion", "DeckState", "Term", "VelocitySegment"]
