"""What composes both sides: the command line and offline runs of follower and leader together."""
