"""What the server's routes share: the settings, the store, the trial and
calibration managers, the WebSocket hub and the lab configuration in use."""
from __future__ import annotations

import threading
from contextlib import nullcontext
from typing import Callable

from ..device_lock import lab_devices
from ..lab_config import LabConfig, lab_folders


class ServerContext:
    """The server's parts, built once by :func:`hil.grf_server.create_app`."""

    def __init__(self, settings, store, hub, manager_factory, jobs_factory):
        self.settings, self.store, self.hub = settings, store, hub
        self._config = settings.config
        self._config_lock = threading.Lock()
        self.robot_pings: dict[str, dict] = {}      # the last ping of each robot outside a trial
        self.recovery: dict | None = None            # what start-up recovery did (GET /api)
        self.jobs = jobs_factory(self.config_now, self.update_config)
        self.manager = manager_factory(self.config_now, self.jobs_busy, self.jobs.estop)

    @property
    def config(self) -> LabConfig:
        return self._config

    def folders(self):
        """The folders a lab file's relative paths resolve against (its own, the data folder)."""
        return lab_folders(self.settings.config_path, self.settings.data_dir)

    def config_now(self) -> LabConfig:
        return self._config

    def update_config(self, change: Callable[[LabConfig], LabConfig]) -> LabConfig:
        """Apply ``change`` (LabConfig -> LabConfig) to the server's lab configuration and persist it."""
        with self._config_lock:
            new = change(self._config)
            locks = self.settings.device_locks      # the new lab's devices are taken before it is saved
            with locks.moving_to(lab_devices(new)) if locks is not None else nullcontext():
                self.settings.save_config(new)
            self._config = self.settings.config = new
            return new

    # ------------------------------------------------------ robots busy?
    def jobs_busy(self) -> str | None:
        """Why a calibration job keeps the robots busy (None: no job drives them).
        The one question the trial manager (a hardware trial's start) and the
        routes ask of the calibration jobs."""
        return "a robot calibration is running: the robots are busy" if self.jobs.driving() else None

    def robots_busy(self) -> str | None:
        """Why the configured robots are not free now: a hardware trial or a
        robot calibration drives them (None: they are free)."""
        hw = self.manager.running_hardware()
        if hw is not None:
            return f"hardware trial {hw.id} is {hw.state}: the robots are busy"
        return self.jobs_busy()
