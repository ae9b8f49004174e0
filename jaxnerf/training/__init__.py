"""The train step as a pure program and what feeds it: the state, the loss, the ray store
(no files, signals or counters between steps: those are a run's, jaxnerf/runs/)."""
