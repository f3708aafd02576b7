/* The rig's side of the ctrlbox protocol (hw/PROTOCOL.md), independent of the hardware: the
 * AVR firmware (main.c) and the host unit test (../test/protocol_test.c) both build this code.
 *
 * The hardware gives it bytes from the host (device_rx_byte), one sample per tick (device_tick)
 * and three functions (hal_*, below). Commands change what the device intends at once; the motor
 * output is written at the next tick, so that it changes on the tick grid as the states do.
 */
#ifndef CTRLBOX_DEVICE_H
#define CTRLBOX_DEVICE_H

#include <stdbool.h>
#include <stdint.h>

#include "counters.h"

#define DEVICE_SYSTEM_ID 1
#define DEVICE_COMPONENT_ID 1
#define PROTOCOL_VERSION 1 /* FURUTA_CONFIG.protocol_version: the host refuses another one */
/* The heartbeat's fields by the names of MAVLink's minimal.xml, whose enums the C headers do not
 * carry (tests/hw/test_link.py checks these values against pymavlink's generated enums). */
#define HEARTBEAT_MAV_TYPE_GENERIC 0
#define HEARTBEAT_MAV_AUTOPILOT_INVALID 8
#define HEARTBEAT_MAV_STATE_ACTIVE 4
#define HEARTBEAT_MAVLINK_VERSION 3 /* MAVLink's wire version, not the dialect's */
/* FURUTA_FAULT_CODE values for board files, which do not include the generated headers
 * (device.c checks them against the dialect). */
#define DEVICE_FAULT_OVERCURRENT 3

typedef struct {
    float voltage_limit;      /* V, commands are clamped to +-this */
    float supply_v;           /* V, what full PWM duty applies */
    uint16_t pwm_full;        /* PWM counts of full duty (TOP + 1) */
    uint16_t counts_per_rev;
    uint16_t rate_hz;
    uint16_t watchdog_ms;
    int32_t arm_limit_counts; /* 0: no limit */
} device_config_t;

typedef struct {
    uint64_t time_us;         /* device time of the sample */
    int32_t theta_counts, alpha_counts;
} device_sample_t;

typedef struct {
    const device_config_t *cfg;
    int16_t pwm;              /* signed PWM counts the motor gets from the next tick on */
    bool enabled, watchdog_tripped, fault, clamped;
    uint16_t fault_code;
    uint32_t command_seq;     /* seq of the last command applied */
    uint32_t state_seq;
    bool commanded_ever;
    uint64_t last_command_us; /* arrival of the last command */
    uint64_t next_heartbeat_us;
    bool absent;              /* the board's sensors are not there: no handshake, no states */
    bool behind;              /* this tick's sample is late: FURUTA_STATUS_BEHIND */
    uint32_t overruns_seen;   /* fw_counters.tick_overruns at the last tick */
} device_t;

/* Nonzero while the device runs behind real time as seen from outside: never written by the
 * firmware itself (0 on a chip); the simulated bench (sim/bench.c) writes it by its symbol while
 * the simulation runs over a period behind the wall clock. With a tick overrun it sets
 * FURUTA_STATUS_BEHIND in the states and heartbeats. */
extern volatile uint8_t fw_behind;

void device_init(device_t *dev, const device_config_t *cfg);
/* One byte from the host; a complete frame is acted on at once. */
void device_rx_byte(device_t *dev, uint8_t byte);
/* The tick: watchdog, motor output, FURUTA_STATE, 1 Hz heartbeat and fault repeat. */
void device_tick(device_t *dev, const device_sample_t *sample);
/* A fault the board detected (e.g. the Qube's amplifier fault): the motor off, FURUTA_FAULT
 * now and at 1 Hz, until a command with enable = 1 (a handshake does not clear it). */
void device_board_fault(device_t *dev, uint64_t time_us, uint16_t code, const char *text);
/* The board's sensors are (not) there. While absent the device answers no handshake and sends
 * no states, so a host says it found no rig, and the motor stays off. */
void device_set_absent(device_t *dev, bool absent);
/* The voltage that `pwm` signed counts apply, V. */
float device_pwm_voltage(const device_t *dev, int16_t pwm);

/* Provided by the hardware layer. */
void hal_motor(int16_t pwm, bool enabled); /* signed counts; |pwm| <= cfg->pwm_full */
bool hal_send(const uint8_t *frame, uint16_t len); /* false: no room, the frame is dropped */
uint64_t hal_now_us(void);

#endif
