<?xml version="1.0"?>
<!--
  ctrlbox_furuta: the MAVLink 2 dialect between the ctrlbox host and a Furuta pendulum rig.
  This file is the single source of truth for the wire; ctrlbox generates its Python code with
  pymavlink's mavgen on first use (hw/PROTOCOL.md describes the exchange for firmware writers).
  It is self-contained: HEARTBEAT is defined exactly as in MAVLink's minimal.xml (same CRC extra).
-->
<mavlink>
  <version>1</version>
  <dialect>0</dialect>
  <enums>
    <enum name="FURUTA_STATUS" bitmask="true">
      <description>Status flags of FURUTA_STATE.</description>
      <entry value="1" name="FURUTA_STATUS_MOTOR_ENABLED">
        <description>The motor amplifier is enabled and applies the last command.</description>
      </entry>
      <entry value="2" name="FURUTA_STATUS_WATCHDOG_TRIPPED">
        <description>No command arrived within the watchdog period: the motor was zeroed.</description>
      </entry>
      <entry value="4" name="FURUTA_STATUS_VOLTAGE_CLAMPED">
        <description>The last command exceeded the voltage limit and was clamped.</description>
      </entry>
      <entry value="8" name="FURUTA_STATUS_FAULT">
        <description>A fault is active (see FURUTA_FAULT); the motor is disabled.</description>
      </entry>
      <entry value="16" name="FURUTA_STATUS_BEHIND">
        <description>The device fell behind real time: this sample was taken over a period late (a tick that came while the previous one was still being handled, or a simulated device behind the wall clock), so states reach the host late.</description>
      </entry>
    </enum>
    <enum name="FURUTA_FAULT_CODE">
      <description>Why the device reported a fault.</description>
      <entry value="0" name="FURUTA_FAULT_NONE"><description>No fault.</description></entry>
      <entry value="1" name="FURUTA_FAULT_WATCHDOG"><description>Commands stopped for longer than the watchdog period.</description></entry>
      <entry value="2" name="FURUTA_FAULT_ARM_LIMIT"><description>The arm left its allowed range.</description></entry>
      <entry value="3" name="FURUTA_FAULT_OVERCURRENT"><description>The motor current exceeded its limit.</description></entry>
      <entry value="4" name="FURUTA_FAULT_BAD_COMMAND"><description>A command was not finite or out of range.</description></entry>
    </enum>
  </enums>
  <messages>
    <message id="0" name="HEARTBEAT">
      <description>The heartbeat message shows that a system is present and responding (as in MAVLink's minimal.xml). Host and device send it at 1 Hz; the host's first heartbeat starts the handshake.</description>
      <field type="uint8_t" name="type">Vehicle or component type (MAV_TYPE); 0 here.</field>
      <field type="uint8_t" name="autopilot">Autopilot type (MAV_AUTOPILOT); 8 (invalid: not an autopilot).</field>
      <field type="uint8_t" name="base_mode">System mode bitmap; 0 here.</field>
      <field type="uint32_t" name="custom_mode">FURUTA_STATUS flags of the sender (device) or 0 (host).</field>
      <field type="uint8_t" name="system_status">System status flag (MAV_STATE); 4 = active.</field>
      <field type="uint8_t_mavlink_version" name="mavlink_version">MAVLink version, not writable by user, gets added by protocol because of magic data type: uint8_t_mavlink_version</field>
    </message>
    <message id="42000" name="FURUTA_STATE">
      <description>Device to host, at the control rate: the encoder counts sampled at time_us.</description>
      <field type="uint64_t" name="time_us" units="us">Device time of the sample since power-up.</field>
      <field type="uint32_t" name="seq">Sample counter, +1 per state message (a gap means lost messages).</field>
      <field type="int32_t" name="theta_counts">Arm encoder, counts since power-up (multi-turn, not wrapped).</field>
      <field type="int32_t" name="alpha_counts">Pendulum encoder, counts since power-up (0 = hanging at power-up).</field>
      <field type="uint32_t" name="command_seq">seq of the last FURUTA_COMMAND applied (for round-trip time).</field>
      <field type="float" name="voltage" units="V">Voltage applied to the motor now (after the device's clamp).</field>
      <field type="uint16_t" name="status" enum="FURUTA_STATUS" display="bitmask">Status flags.</field>
    </message>
    <message id="42001" name="FURUTA_COMMAND">
      <description>Host to device, once per state message: the motor voltage to hold until the next command.</description>
      <field type="uint32_t" name="seq">Command counter, +1 per command.</field>
      <field type="float" name="voltage" units="V">Motor voltage; the device clamps it to its voltage limit.</field>
      <field type="uint8_t" name="enable">1: drive the motor; 0: zero volts and disable the amplifier.</field>
    </message>
    <message id="42002" name="FURUTA_FAULT">
      <description>Device to host when a fault occurs (and at 1 Hz while it lasts).</description>
      <field type="uint64_t" name="time_us" units="us">Device time of the fault.</field>
      <field type="uint16_t" name="code" enum="FURUTA_FAULT_CODE">What went wrong.</field>
      <field type="char[40]" name="text">Human-readable detail.</field>
    </message>
    <message id="42003" name="FURUTA_CONFIG">
      <description>Device to host, after each host heartbeat until the host starts commanding: what the device is.</description>
      <field type="uint16_t" name="protocol_version">Version of this dialect the firmware implements (1).</field>
      <field type="uint16_t" name="counts_per_rev">Encoder counts per revolution (both encoders).</field>
      <field type="uint16_t" name="rate_hz" units="Hz">Rate of FURUTA_STATE messages.</field>
      <field type="uint16_t" name="watchdog_ms" units="ms">The motor is zeroed when no command arrives for this long.</field>
      <field type="float" name="voltage_limit" units="V">The device clamps commands to +-voltage_limit.</field>
    </message>
  </messages>
</mavlink>
