"""Model-management strategies of SC: generation- and individual-based control."""
