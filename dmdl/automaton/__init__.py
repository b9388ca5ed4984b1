"""The hybrid-automaton executor: modes, guards, resets, and the run loop over a plant backend."""
