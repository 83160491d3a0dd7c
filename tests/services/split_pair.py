"""The split loop's two in-process services for tests that drive them directly: a SafetyService and
a ControllerService (double integrator, robot r0) on real ServiceNodes through a real router."""

import contextlib
from collections.abc import Iterator
from pathlib import Path

from services.controller.service import ControllerConfig, ControllerService
from services.safety.service import SafetyConfig, SafetyService
from shared.wire.config import zenoh_config
from shared.wire.keys import Keys
from shared.wire.node import ServiceNode
from tests.helpers_proc import router


@contextlib.contextmanager
def safety_and_controller(log_dir: Path) -> Iterator[tuple[SafetyService, ControllerService]]:
    with contextlib.ExitStack() as st:
        ep = st.enter_context(router(log_dir))
        safety_node = st.enter_context(ServiceNode("safety", Keys("r0"), zenoh_config(connect=[ep])))
        ctl_node = st.enter_context(ServiceNode("controller", Keys("r0"), zenoh_config(connect=[ep])))
        safety = SafetyService(SafetyConfig(connect=[ep], model="double_integrator"), safety_node)
        ctl = ControllerService(ControllerConfig(connect=[ep], model="double_integrator"), ctl_node)
        yield safety, ctl
