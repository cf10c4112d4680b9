"""``safefollow service router``: a zenoh router in a Python session.

Every service is its client (all traffic goes through it); peers, if configured, meet here.
A Python session in router mode serves here, so the default stack needs no ``zenohd`` binary.
"""

from __future__ import annotations

from collections.abc import Sequence

from pydantic import BaseModel, ConfigDict, Field

from schemas.models import ServiceState
from services.runtime import RuntimeSettings, ServiceRuntime, load_config
from services.runtime.args import runtime_overrides, service_parser
from services.runtime.config import DEFAULT_ZENOH_PORT, ZenohSettings


class RouterConfig(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")
    runtime: RuntimeSettings = Field(
        default=RuntimeSettings(
            zenoh=ZenohSettings(
                mode="router", listen=(f"tcp/127.0.0.1:{DEFAULT_ZENOH_PORT}",), connect=()
            )
        )
    )


def main(argv: Sequence[str]) -> int:
    parser = service_parser("safefollow service router", __doc__.splitlines()[0])
    args = parser.parse_args(list(argv))
    router_defaults = {"runtime": RouterConfig().runtime.model_dump(mode="json")}
    config = load_config(RouterConfig, args.config, section="router",
                         overrides=runtime_overrides(args), defaults=router_defaults)
    with ServiceRuntime("router", config.runtime, scope="system") as rt:
        rt.set_state(ServiceState.OK, "listening on " + ", ".join(config.runtime.zenoh.listen))
        while not rt.wait(0.2):
            pass
    return 0
