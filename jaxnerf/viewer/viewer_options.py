"""The live viewer's options (a part of the one Config, jaxnerf/config.py composes it):
what this command shows of the run, never compared when it resumes."""

from __future__ import annotations

import dataclasses

from jaxnerf.option_rules import option


@dataclasses.dataclass(frozen=True)
class ViewerOptions:
    """The viewer's fields of Config."""

    viewer: bool = option(
        False,
        "Serve the live 3D viewer of the current parameters beside training on "
        "http://127.0.0.1:<viewer_port>/ (viser: pip install -e '.[viewer]'; docs/looking.md). "
        "It renders quarter-size frames only while a browser looks, in at most a tenth of the "
        "time; a browser on the training machine also spends its cores on WebGL "
        "(python -m experiments.viewer_overhead measures the cost).",
        compiled=False,
        compared_on_resume=False,
    )
    viewer_port: int = option(
        8080, "Port of --viewer's server.", compiled=False, compared_on_resume=False
    )
