"""From a rig file to device objects: the stimulator's protocol object, the sensors, the stimulation settings.

Nothing is opened here: a protocol object opens its port when initialised, a sensor when started.
"""

from __future__ import annotations

from ..extras import require
from ..model import Participant
from .base import Sensor, StimulationSettings, StimulatorProtocol
from .rigfile import RigFile, SensorSection

__all__ = ["settings_for", "open_stimulator", "open_sensor"]


def settings_for(rig: RigFile, participant: Participant) -> StimulationSettings:
    """The stimulator settings of a session: the rig file's channels, pulse and frequency, and the stricter of
    the participant's and the rig's hard current limits.

    Parameters
    ----------
    rig : RigFile
        The rig.
    participant : Participant
        Whose limit applies.
    """
    s = rig.stimulator
    return StimulationSettings(
        s.channel_list, s.pulse_width_us, s.frequency_hz, rig.current_limit_mA(participant.stimulation.I_max_mA)
    )


def open_stimulator(rig: RigFile) -> StimulatorProtocol:
    """The stimulator protocol object for the rig file's ``[stimulator]`` (the port opens on initialise).

    Parameters
    ----------
    rig : RigFile
        The rig.
    """
    s = rig.stimulator
    if s.device == "rehastim2":
        from .sciencemode2 import RehaStim2

        return RehaStim2(s.port)
    require("science_mode_4", "hardware", "the P24 driver")
    from .sciencemode4 import P24

    return P24(s.port)


def open_sensor(
    section: SensorSection,
    quantity: str,
    *,
    angle_sensor: Sensor | None = None,
    encoder_torque: SensorSection | None = None,
) -> Sensor:
    """The sensor of an ``[angle]`` or ``[torque]`` table (not started).

    Parameters
    ----------
    section : SensorSection
        The table.
    quantity : {"angle", "torque"}
        What it measures.
    angle_sensor : Sensor, optional
        The angle's serial encoder, whose line carries the torque field (``torque.device = "serial-encoder"``).
    encoder_torque : SensorSection, optional
        For the angle's serial encoder: the ``[torque]`` table that reads its line's torque field (its scale).
    """
    if section.device == "serial-encoder":
        from .encoder import EncoderTorque, SerialEncoder

        if quantity == "torque":
            assert isinstance(angle_sensor, SerialEncoder)  # the rig file's checks guarantee it
            return EncoderTorque(angle_sensor)
        assert section.port is not None and section.counts_per_rev is not None
        return SerialEncoder(
            section.port,
            counts_per_rev=section.counts_per_rev,
            offset_deg=section.offset_deg,
            invert=section.invert,
            baud=section.baud,
            stale_after_s=section.stale_after_s,
            torque_Nm_per_count=encoder_torque.Nm_per_count if encoder_torque else None,
            torque_offset_counts=encoder_torque.offset_counts if encoder_torque else 0.0,
        )
    if section.device == "lsl":
        from .lsl import LslSensor

        assert section.stream is not None
        unit = section.unit or ("Nm" if quantity == "torque" else "deg")
        return LslSensor(
            section.stream,
            channel=section.channel,
            unit=unit,
            timeout_s=section.timeout_s,
            stale_after_s=section.stale_after_s,
        )
    from .nidaq import NidaqAnalog, NidaqEncoder

    assert section.physical_channel is not None
    if section.kind == "encoder":
        assert section.pulses_per_rev is not None
        return NidaqEncoder(
            section.physical_channel,
            pulses_per_rev=section.pulses_per_rev,
            offset_deg=section.offset_deg,
            invert=section.invert,
            sample_rate_hz=section.sample_rate_hz,
            stale_after_s=section.stale_after_s,
        )
    if quantity == "torque":
        return NidaqAnalog(
            section.physical_channel,
            Nm_per_volt=section.Nm_per_volt,
            offset_v=section.offset_v,
            sample_rate_hz=section.sample_rate_hz,
            stale_after_s=section.stale_after_s,
        )
    return NidaqAnalog(
        section.physical_channel,
        volts_per_deg=section.volts_per_deg,
        offset_v=section.offset_v,
        sample_rate_hz=section.sample_rate_hz,
        stale_after_s=section.stale_after_s,
    )
