/* The rig's side of the ctrlbox protocol; see device.h and hw/PROTOCOL.md. */
#include "device.h"

#include <math.h>
#include <string.h>

/* One channel (the host), and payloads no longer than our longest message (FURUTA_FAULT, 50
 * bytes): it saves RAM, and a frame whose corrupted LEN claims more is refused at its header
 * instead of swallowing the next commands while the parser waits for 255 bytes. */
#define MAVLINK_COMM_NUM_BUFFERS 1
#define MAVLINK_MAX_PAYLOAD_LEN 50
/* The protocol does not sign frames (PROTOCOL.md): no signing code, and its 256-byte SHA-256
 * table stays out of RAM. A signed frame is dropped below, since it cannot be checked. */
#define MAVLINK_NO_SIGNATURE_CHECK
#define MAVLINK_NO_SIGN_PACKET
#include "furuta/mavlink.h"

#define CHAN MAVLINK_COMM_0
_Static_assert(DEVICE_FAULT_OVERCURRENT == FURUTA_FAULT_OVERCURRENT, "device.h is out of date");
#ifndef DEVICE_TRACE_COMMAND /* the host unit test sees each decoded command through this */
#define DEVICE_TRACE_COMMAND(seq, voltage, enable)
#endif

volatile fw_counters_t fw_counters;
volatile uint8_t fw_behind;

static mavlink_message_t rx_msg, tx_msg;
static mavlink_status_t rx_status;
static uint8_t tx_frame[MAVLINK_NUM_NON_PAYLOAD_BYTES + MAVLINK_MAX_PAYLOAD_LEN];

void device_init(device_t *dev, const device_config_t *cfg) {
    memset(dev, 0, sizeof(*dev));
    dev->cfg = cfg;
}

static void send_tx(void) {
    uint16_t len = mavlink_msg_to_send_buffer(tx_frame, &tx_msg);
    if (!hal_send(tx_frame, len))
        fw_counters.tx_dropped++;
}

static uint16_t status_flags(const device_t *dev) {
    uint16_t flags = dev->enabled ? FURUTA_STATUS_MOTOR_ENABLED : 0;
    if (dev->watchdog_tripped)
        flags |= FURUTA_STATUS_WATCHDOG_TRIPPED | FURUTA_STATUS_FAULT;
    if (dev->clamped)
        flags |= FURUTA_STATUS_VOLTAGE_CLAMPED;
    if (dev->fault)
        flags |= FURUTA_STATUS_FAULT;
    if (dev->behind)
        flags |= FURUTA_STATUS_BEHIND;
    return flags;
}

static void send_heartbeat(const device_t *dev) {
    /* Packed by hand: the generated pack writes the dialect's <version> (1) into
     * mavlink_version, where PROTOCOL.md and the host's own heartbeat have MAVLink's 3. */
    uint16_t flags = status_flags(dev);
    const uint8_t buf[MAVLINK_MSG_ID_HEARTBEAT_LEN] = {
        flags & 0xFF, flags >> 8, 0, 0, /* custom_mode, little-endian */
        HEARTBEAT_MAV_TYPE_GENERIC,
        HEARTBEAT_MAV_AUTOPILOT_INVALID, /* not an autopilot */
        0,                               /* base_mode: no flag applies */
        HEARTBEAT_MAV_STATE_ACTIVE,
        HEARTBEAT_MAVLINK_VERSION,
    };
    memcpy(_MAV_PAYLOAD_NON_CONST(&tx_msg), buf, sizeof(buf));
    tx_msg.msgid = MAVLINK_MSG_ID_HEARTBEAT;
    mavlink_finalize_message_chan(&tx_msg, DEVICE_SYSTEM_ID, DEVICE_COMPONENT_ID, CHAN,
                                  MAVLINK_MSG_ID_HEARTBEAT_MIN_LEN, MAVLINK_MSG_ID_HEARTBEAT_LEN,
                                  MAVLINK_MSG_ID_HEARTBEAT_CRC);
    send_tx();
}

static void send_config(const device_t *dev) {
    const device_config_t *c = dev->cfg;
    mavlink_msg_furuta_config_pack_chan(DEVICE_SYSTEM_ID, DEVICE_COMPONENT_ID, CHAN, &tx_msg,
                                        PROTOCOL_VERSION, c->counts_per_rev, c->rate_hz,
                                        c->watchdog_ms, c->voltage_limit);
    send_tx();
}

static void send_fault(uint64_t time_us, uint16_t code, const char *text) {
    char padded[40] = {0}; /* the generated pack copies all 40 bytes of the field */
    size_t len = strlen(text);
    memcpy(padded, text, len < sizeof(padded) ? len : sizeof(padded));
    mavlink_msg_furuta_fault_pack_chan(DEVICE_SYSTEM_ID, DEVICE_COMPONENT_ID, CHAN, &tx_msg, time_us,
                                       code, padded);
    send_tx();
}

float device_pwm_voltage(const device_t *dev, int16_t pwm) {
    return (float)pwm * dev->cfg->supply_v / (float)dev->cfg->pwm_full;
}

static void disable(device_t *dev) {
    dev->pwm = 0;
    dev->enabled = dev->clamped = false;
}

static bool commanded(const device_t *dev, uint64_t now_us) {
    /* Signed: a command parsed after the tick's sample is "later" than that sample. */
    int64_t silent = (int64_t)(now_us - dev->last_command_us);
    return dev->commanded_ever && silent < (int64_t)dev->cfg->watchdog_ms * 1000;
}

static void apply_command(device_t *dev, uint32_t seq, float voltage, uint8_t enable) {
    uint64_t now = hal_now_us();
    DEVICE_TRACE_COMMAND(seq, voltage, enable);
    fw_counters.commands++;
    dev->last_command_us = now;
    dev->commanded_ever = true;
    if (enable == 0) {
        disable(dev);
        dev->command_seq = seq;
    } else if (enable != 1 || !isfinite(voltage)) {
        disable(dev);
        dev->fault = true;
        dev->fault_code = FURUTA_FAULT_BAD_COMMAND;
        fw_counters.bad_commands++;
        send_fault(now, FURUTA_FAULT_BAD_COMMAND, "bad command");
    } else {
        float limit = dev->cfg->voltage_limit;
        float v = voltage > limit ? limit : voltage < -limit ? -limit : voltage;
        long pwm = lroundf(v / dev->cfg->supply_v * (float)dev->cfg->pwm_full);
        long full = dev->cfg->pwm_full; /* a limit above the supply still gives full duty */
        dev->pwm = (int16_t)(pwm > full ? full : pwm < -full ? -full : pwm);
        dev->clamped = v != voltage;
        dev->enabled = true;
        dev->watchdog_tripped = dev->fault = false;
        dev->fault_code = FURUTA_FAULT_NONE;
        dev->command_seq = seq;
    }
}

void device_board_fault(device_t *dev, uint64_t time_us, uint16_t code, const char *text) {
    if (dev->fault && dev->fault_code == code)
        return; /* latched already; repeated at 1 Hz by the tick */
    disable(dev);
    dev->fault = true;
    dev->fault_code = code;
    send_fault(time_us, code, text);
}

void device_set_absent(device_t *dev, bool absent) { dev->absent = absent; }

static const char *fault_text(uint16_t code) {
    switch (code) {
    case FURUTA_FAULT_ARM_LIMIT:
        return "arm beyond its limit";
    case FURUTA_FAULT_OVERCURRENT:
        return "amplifier fault";
    default:
        return "bad command";
    }
}

static void handle_frame(device_t *dev, const mavlink_message_t *msg) {
    if (msg->sysid == DEVICE_SYSTEM_ID || dev->absent)
        return; /* our own frames echoed by a port left in cooked mode; or no rig to offer */
    switch (msg->msgid) {
    case MAVLINK_MSG_ID_HEARTBEAT:
        if (!commanded(dev, hal_now_us())) { /* the handshake, until a host commands */
            /* A new host: a latched watchdog trip or bad command belongs to the host that left
             * (PROTOCOL.md). The motor stays off until this host enables it; an arm-limit fault
             * has a physical cause and stays. */
            dev->watchdog_tripped = false;
            if (dev->fault && dev->fault_code == FURUTA_FAULT_BAD_COMMAND) {
                dev->fault = false;
                dev->fault_code = FURUTA_FAULT_NONE;
            }
            send_heartbeat(dev);
            send_config(dev);
        }
        break;
    case MAVLINK_MSG_ID_FURUTA_COMMAND: {
        mavlink_furuta_command_t cmd;
        mavlink_msg_furuta_command_decode(msg, &cmd); /* pads a trimmed payload with zeros */
        apply_command(dev, cmd.seq, cmd.voltage, cmd.enable);
        break;
    }
    default:
        break; /* known to the dialect but not for a device (FURUTA_STATE, ...): ignored */
    }
}

void device_rx_byte(device_t *dev, uint8_t byte) {
    uint8_t framing = mavlink_frame_char(CHAN, byte, &rx_msg, &rx_status);
    fw_counters.rx_parse_errors += rx_status.packet_rx_drop_count; /* header errors, this byte */
    if (framing == MAVLINK_FRAMING_BAD_CRC) {
        if (mavlink_get_msg_entry(rx_msg.msgid) == NULL)
            fw_counters.rx_unknown++;
        else
            fw_counters.rx_bad_crc++;
        return;
    }
    if (framing != MAVLINK_FRAMING_OK)
        return;
    if (rx_msg.magic != MAVLINK_STX || (rx_msg.incompat_flags & MAVLINK_IFLAG_SIGNED)) {
        /* MAVLink 1 and signed frames are not part of the protocol */
        fw_counters.rx_parse_errors++;
        return;
    }
    fw_counters.rx_frames++;
    handle_frame(dev, &rx_msg);
}

void device_tick(device_t *dev, const device_sample_t *s) {
    const device_config_t *c = dev->cfg;
    uint64_t now = s->time_us;
    /* Behind real time: a tick came while the previous one was pending (the sample is over a
     * period old when it leaves), or the bench says its simulation is behind the wall clock. */
    uint32_t overruns = fw_counters.tick_overruns;
    dev->behind = fw_behind || overruns != dev->overruns_seen;
    dev->overruns_seen = overruns;
    if (dev->absent) {
        disable(dev);
        hal_motor(0, false);
        return;
    }
    if (dev->enabled && !commanded(dev, now)) {
        disable(dev);
        dev->watchdog_tripped = true;
        fw_counters.watchdog_trips++;
        send_fault(now, FURUTA_FAULT_WATCHDOG, "no command within the watchdog");
    }
    int32_t theta = s->theta_counts;
    if (dev->enabled && c->arm_limit_counts > 0 &&
        (theta > c->arm_limit_counts || theta < -c->arm_limit_counts)) {
        disable(dev);
        dev->fault = true;
        dev->fault_code = FURUTA_FAULT_ARM_LIMIT;
        fw_counters.arm_limit_trips++;
        send_fault(now, FURUTA_FAULT_ARM_LIMIT, "arm beyond its limit");
    }
    hal_motor(dev->enabled ? dev->pwm : 0, dev->enabled);
    float applied = dev->enabled ? device_pwm_voltage(dev, dev->pwm) : 0.0f;
    mavlink_msg_furuta_state_pack_chan(DEVICE_SYSTEM_ID, DEVICE_COMPONENT_ID, CHAN, &tx_msg, now,
                                       dev->state_seq++, s->theta_counts, s->alpha_counts,
                                       dev->command_seq, applied, status_flags(dev));
    send_tx();
    if (now >= dev->next_heartbeat_us) { /* 1 Hz, with an active fault repeated */
        send_heartbeat(dev);
        if (dev->watchdog_tripped)
            send_fault(now, FURUTA_FAULT_WATCHDOG, "watchdog tripped");
        else if (dev->fault)
            send_fault(now, dev->fault_code, fault_text(dev->fault_code));
        dev->next_heartbeat_us += 1000000;
    }
    fw_counters.ticks++;
}
