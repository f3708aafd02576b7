/* The firmware's protocol code (src/device.c) built for this machine: a unit test.
 *
 *   protocol_test decode HEX...     feed the bytes to the firmware's parser; print each command
 *                                   it decoded as one JSON line
 *   protocol_test encode SEQ VOLTAGE ENABLE PACKET_SEQ
 *                                   the FURUTA_COMMAND frame a host would send, as hex
 *   protocol_test selftest          the device's rules (handshake, clamp, watchdog, faults,
 *                                   disable, bad frames) against a fake clock and motor
 *
 * tests/hw/test_firmware.py feeds it PROTOCOL.md's worked examples. Exit status 0 on success.
 */
#include <inttypes.h>
#include <stdio.h>
#include <stdlib.h>

static void trace_command(uint32_t seq, float voltage, uint8_t enable);
#define DEVICE_TRACE_COMMAND(seq, voltage, enable) trace_command(seq, voltage, enable)
#include "../src/device.c"

/* ------------------------------------------------------------------ fakes */
static uint64_t now_us;
static int16_t motor_pwm = -1;
static bool motor_enabled = true;
static mavlink_message_t sent[16];
static int n_sent;
static bool print_commands;

uint64_t hal_now_us(void) { return now_us; }

void hal_motor(int16_t pwm, bool enabled) {
    motor_pwm = pwm;
    motor_enabled = enabled;
}

bool hal_send(const uint8_t *frame, uint16_t len) {
    /* Decode what the device sent with a parser of its own (not the device's channel). */
    static mavlink_message_t msg;
    static mavlink_status_t st;
    for (uint16_t i = 0; i < len; i++) {
        if (mavlink_frame_char_buffer(&msg, &st, frame[i], &msg, NULL) == MAVLINK_FRAMING_OK &&
            n_sent < 16)
            sent[n_sent++] = msg;
    }
    return true;
}

static void trace_command(uint32_t seq, float voltage, uint8_t enable) {
    if (print_commands)
        printf("{\"seq\": %" PRIu32 ", \"voltage\": %.9g, \"enable\": %u}\n", seq, (double)voltage,
               enable);
}

/* ------------------------------------------------------------------ helpers */
static int failures;
#define CHECK(cond)                                                      \
    do {                                                                 \
        if (!(cond)) {                                                   \
            fprintf(stderr, "%s:%d: check failed: %s\n", __FILE__, __LINE__, #cond); \
            failures++;                                                  \
        }                                                                \
    } while (0)

static uint8_t host_seq; /* the host's packet SEQ */

static uint16_t host_frame(uint8_t *out, const mavlink_message_t *msg) {
    return mavlink_msg_to_send_buffer(out, msg);
}

static void feed(device_t *dev, const uint8_t *bytes, uint16_t len) {
    for (uint16_t i = 0; i < len; i++)
        device_rx_byte(dev, bytes[i]);
}

static uint16_t command_frame(uint8_t *out, uint32_t seq, float voltage, uint8_t enable) {
    mavlink_message_t msg;
    mavlink_status_t host = {0}; /* the host's own link status: its packet SEQ */
    host.current_tx_seq = host_seq++;
    mavlink_msg_furuta_command_pack_status(255, 1, &host, &msg, seq, voltage, enable);
    return host_frame(out, &msg);
}

static void send_command(device_t *dev, uint32_t seq, float voltage, uint8_t enable) {
    uint8_t buf[64];
    feed(dev, buf, command_frame(buf, seq, voltage, enable));
}

static void send_heartbeat_from_host(device_t *dev) {
    uint8_t buf[64];
    mavlink_message_t msg;
    mavlink_status_t host = {0};
    host.current_tx_seq = host_seq++;
    mavlink_msg_heartbeat_pack_status(255, 1, &host, &msg, 0, 8, 0, 0, 4);
    feed(dev, buf, host_frame(buf, &msg));
}

static void tick(device_t *dev) {
    device_sample_t s = {.time_us = now_us, .theta_counts = 10, .alpha_counts = -3};
    device_tick(dev, &s);
}

static const mavlink_message_t *find(uint32_t msgid) {
    for (int i = 0; i < n_sent; i++)
        if (sent[i].msgid == msgid)
            return &sent[i];
    return NULL;
}

/* ------------------------------------------------------------------ modes */
static int decode(int argc, char **argv) {
    static device_config_t cfg = {5.0f, 12.0f, 800, 2048, 250, 50, 0};
    device_t dev;
    device_init(&dev, &cfg);
    print_commands = true;
    for (int i = 0; i < argc; i++)
        device_rx_byte(&dev, (uint8_t)strtoul(argv[i], NULL, 16));
    return 0;
}

static int encode(char **argv) {
    uint8_t buf[64];
    host_seq = (uint8_t)atoi(argv[3]);
    uint16_t len = command_frame(buf, (uint32_t)strtoul(argv[0], NULL, 10), strtof(argv[1], NULL),
                                 (uint8_t)atoi(argv[2]));
    for (uint16_t i = 0; i < len; i++)
        printf("%s%02X", i ? " " : "", buf[i]);
    printf("\n");
    return 0;
}

static int selftest(void) {
    static device_config_t cfg = {5.0f, 12.0f, 800, 2048, 250, 50, 0};
    device_t dev;
    device_init(&dev, &cfg);
    const mavlink_message_t *m;

    /* Handshake: a host heartbeat is answered with a heartbeat and the configuration. */
    send_heartbeat_from_host(&dev);
    CHECK(n_sent == 2 && sent[0].msgid == 0 && sent[1].msgid == MAVLINK_MSG_ID_FURUTA_CONFIG);
    CHECK(_MAV_PAYLOAD(&sent[0])[8] == 3); /* mavlink_version as PROTOCOL.md has it */
    CHECK(mavlink_msg_furuta_config_get_rate_hz(&sent[1]) == 250);
    CHECK(mavlink_msg_furuta_config_get_watchdog_ms(&sent[1]) == 50);
    CHECK(mavlink_msg_furuta_config_get_voltage_limit(&sent[1]) == 5.0f);
    CHECK(sent[0].sysid == 1 && sent[0].compid == 1 && sent[1].seq == (uint8_t)(sent[0].seq + 1));

    /* Nothing reaches the motor before a tick; at the tick the command does, and the state. */
    n_sent = 0;
    now_us = 1000;
    send_command(&dev, 1, 1.5f, 1);
    CHECK(motor_pwm == -1);
    now_us = 4000;
    tick(&dev);
    CHECK(motor_pwm == 100 && motor_enabled); /* 1.5 V of 12 V in 800 counts */
    m = find(MAVLINK_MSG_ID_FURUTA_STATE);
    CHECK(m && mavlink_msg_furuta_state_get_command_seq(m) == 1);
    CHECK(m && mavlink_msg_furuta_state_get_voltage(m) == 1.5f);
    CHECK(m && mavlink_msg_furuta_state_get_status(m) == FURUTA_STATUS_MOTOR_ENABLED);
    CHECK(m && mavlink_msg_furuta_state_get_seq(m) == 0 && mavlink_msg_furuta_state_get_time_us(m) == 4000);
    CHECK(m && mavlink_msg_furuta_state_get_theta_counts(m) == 10);
    CHECK(m && mavlink_msg_furuta_state_get_alpha_counts(m) == -3);
    CHECK(find(0) != NULL); /* the first tick's heartbeat */

    /* While commanded, a host heartbeat gets no configuration. */
    n_sent = 0;
    send_heartbeat_from_host(&dev);
    CHECK(n_sent == 0);

    /* Clamp at the voltage limit, and say so. */
    send_command(&dev, 2, -7.0f, 1);
    n_sent = 0;
    now_us = 8000;
    tick(&dev);
    CHECK(motor_pwm == -333 && motor_enabled); /* -5 V */
    m = find(MAVLINK_MSG_ID_FURUTA_STATE);
    CHECK(m && mavlink_msg_furuta_state_get_status(m) ==
                   (FURUTA_STATUS_MOTOR_ENABLED | FURUTA_STATUS_VOLTAGE_CLAMPED));
    CHECK(m && mavlink_msg_furuta_state_get_seq(m) == 1);

    /* Watchdog: the last command came at 8000 + 0 us; 49.9 ms later still driving, 50 ms off. */
    send_command(&dev, 3, 2.0f, 1); /* at now_us = 8000 */
    now_us = 8000 + 49999;
    n_sent = 0;
    tick(&dev);
    CHECK(motor_enabled && motor_pwm == 133 && find(MAVLINK_MSG_ID_FURUTA_FAULT) == NULL);
    now_us = 8000 + 50000;
    n_sent = 0;
    tick(&dev);
    CHECK(!motor_enabled && motor_pwm == 0);
    m = find(MAVLINK_MSG_ID_FURUTA_FAULT);
    CHECK(m && mavlink_msg_furuta_fault_get_code(m) == FURUTA_FAULT_WATCHDOG);
    m = find(MAVLINK_MSG_ID_FURUTA_STATE);
    CHECK(m && mavlink_msg_furuta_state_get_status(m) ==
                   (FURUTA_STATUS_WATCHDOG_TRIPPED | FURUTA_STATUS_FAULT));
    CHECK(fw_counters.watchdog_trips == 1);
    /* ... the configuration again for a host that reconnects, the fault repeated at 1 Hz ... */
    n_sent = 0;
    now_us = 1000000 + 4000;
    tick(&dev);
    m = find(MAVLINK_MSG_ID_FURUTA_FAULT);
    CHECK(find(0) && m && mavlink_msg_furuta_fault_get_code(m) == FURUTA_FAULT_WATCHDOG);
    /* ... until a new host's handshake (which clears the latch, the motor still off) ... */
    n_sent = 0;
    send_heartbeat_from_host(&dev);
    CHECK(find(MAVLINK_MSG_ID_FURUTA_CONFIG) != NULL);
    CHECK(_MAV_PAYLOAD(find(0))[0] == 0); /* custom_mode: no flags, not even MOTOR_ENABLED */
    now_us += 4000;
    n_sent = 0;
    tick(&dev);
    CHECK(!motor_enabled && find(MAVLINK_MSG_ID_FURUTA_FAULT) == NULL);
    /* ... or a command with enable = 1. */
    send_command(&dev, 4, 0.5f, 1);
    now_us += 4000;
    n_sent = 0;
    tick(&dev);
    m = find(MAVLINK_MSG_ID_FURUTA_STATE);
    CHECK(motor_enabled && motor_pwm == 33);
    CHECK(m && mavlink_msg_furuta_state_get_status(m) == FURUTA_STATUS_MOTOR_ENABLED);

    /* A command that is not finite: motor off, fault. */
    n_sent = 0;
    send_command(&dev, 5, NAN, 1);
    m = find(MAVLINK_MSG_ID_FURUTA_FAULT);
    CHECK(m && mavlink_msg_furuta_fault_get_code(m) == FURUTA_FAULT_BAD_COMMAND);
    now_us += 4000;
    tick(&dev);
    CHECK(!motor_enabled && motor_pwm == 0 && fw_counters.bad_commands == 1);
    send_command(&dev, 6, 1.0f, 2); /* enable neither 0 nor 1 */
    CHECK(fw_counters.bad_commands == 2);

    /* Disable: zero at the next tick, amplifier off, its seq reported. */
    send_command(&dev, 7, 1.0f, 1);
    now_us += 4000;
    tick(&dev);
    CHECK(motor_enabled && motor_pwm == 67);
    send_command(&dev, 8, 0.0f, 0);
    CHECK(motor_enabled); /* not before the tick */
    now_us += 4000;
    n_sent = 0;
    tick(&dev);
    m = find(MAVLINK_MSG_ID_FURUTA_STATE);
    CHECK(!motor_enabled && motor_pwm == 0);
    CHECK(m && mavlink_msg_furuta_state_get_command_seq(m) == 8);
    CHECK(m && mavlink_msg_furuta_state_get_status(m) == 0);

    /* Bad frames are dropped and counted; the next good frame is still decoded. */
    uint8_t buf[64];
    uint16_t len = command_frame(buf, 9, 3.0f, 1);
    buf[12] ^= 0x40; /* a payload byte: the checksum fails */
    feed(&dev, buf, len);
    CHECK(fw_counters.rx_bad_crc == 1 && dev.command_seq == 8);
    mavlink_message_t unknown;
    mavlink_status_t host = {0};
    mavlink_msg_furuta_command_pack_status(255, 1, &host, &unknown, 10, 3.0f, 1);
    unknown.msgid = 42099; /* re-finalized with CRC extra 0, as a sender of another dialect */
    mavlink_finalize_message_buffer(&unknown, 255, 1, &host, 9, 9, 0);
    feed(&dev, buf, host_frame(buf, &unknown));
    CHECK(fw_counters.rx_unknown == 1 && dev.command_seq == 8);
    const uint8_t too_long[] = {0xFD, 200, 0, 0, 0, 255, 1, 0x11, 0xA4, 0};
    feed(&dev, too_long, sizeof(too_long));
    CHECK(fw_counters.rx_parse_errors >= 1);
    send_command(&dev, 11, 1.0f, 1);
    CHECK(dev.command_seq == 11 && dev.enabled);

    /* Arm limit (when configured): motor off and a fault. */
    cfg.arm_limit_counts = 5;
    now_us += 4000;
    n_sent = 0;
    tick(&dev); /* theta_counts = 10 */
    m = find(MAVLINK_MSG_ID_FURUTA_FAULT);
    CHECK(m && mavlink_msg_furuta_fault_get_code(m) == FURUTA_FAULT_ARM_LIMIT && !motor_enabled);

    /* A board fault (the Qube's amplifier): motor off, OVERCURRENT, kept over a handshake,
     * cleared by a command with enable = 1. */
    cfg.arm_limit_counts = 0;
    send_command(&dev, 12, 1.0f, 1);
    n_sent = 0;
    device_board_fault(&dev, now_us, DEVICE_FAULT_OVERCURRENT, "qube: amplifier fault");
    m = find(MAVLINK_MSG_ID_FURUTA_FAULT);
    CHECK(m && mavlink_msg_furuta_fault_get_code(m) == FURUTA_FAULT_OVERCURRENT);
    now_us += 300000; /* long enough for the handshake to be answered */
    send_heartbeat_from_host(&dev);
    now_us += 4000;
    n_sent = 0;
    tick(&dev);
    m = find(MAVLINK_MSG_ID_FURUTA_STATE);
    CHECK(!motor_enabled && m && (mavlink_msg_furuta_state_get_status(m) & FURUTA_STATUS_FAULT));
    send_command(&dev, 13, 1.0f, 1);
    now_us += 4000;
    tick(&dev);
    CHECK(motor_enabled);

    /* Behind real time: a tick overrun, or the bench's flag, marks that tick's state (and
     * only while it lasts). */
    n_sent = 0;
    now_us += 4000;
    tick(&dev);
    m = find(MAVLINK_MSG_ID_FURUTA_STATE);
    CHECK(m && !(mavlink_msg_furuta_state_get_status(m) & FURUTA_STATUS_BEHIND));
    fw_counters.tick_overruns++;
    n_sent = 0;
    now_us += 4000;
    tick(&dev);
    m = find(MAVLINK_MSG_ID_FURUTA_STATE);
    CHECK(m && (mavlink_msg_furuta_state_get_status(m) & FURUTA_STATUS_BEHIND));
    n_sent = 0;
    now_us += 4000;
    tick(&dev);
    m = find(MAVLINK_MSG_ID_FURUTA_STATE);
    CHECK(m && !(mavlink_msg_furuta_state_get_status(m) & FURUTA_STATUS_BEHIND));
    fw_behind = 1;
    n_sent = 0;
    now_us += 4000;
    tick(&dev);
    m = find(MAVLINK_MSG_ID_FURUTA_STATE);
    CHECK(m && (mavlink_msg_furuta_state_get_status(m) & FURUTA_STATUS_BEHIND));
    fw_behind = 0;

    /* Absent sensors (no Qube on the SPI): no handshake, no states, the motor off. */
    device_set_absent(&dev, true);
    n_sent = 0;
    now_us += 300000;
    send_heartbeat_from_host(&dev);
    tick(&dev);
    CHECK(n_sent == 0 && !motor_enabled);
    device_set_absent(&dev, false);
    send_heartbeat_from_host(&dev);
    CHECK(find(MAVLINK_MSG_ID_FURUTA_CONFIG) != NULL);

    if (failures)
        fprintf(stderr, "%d check(s) failed\n", failures);
    else
        printf("selftest: all checks passed\n");
    return failures ? 1 : 0;
}

int main(int argc, char **argv) {
    if (argc >= 2 && !strcmp(argv[1], "decode"))
        return decode(argc - 2, argv + 2);
    if (argc == 6 && !strcmp(argv[1], "encode"))
        return encode(argv + 2);
    if (argc == 2 && !strcmp(argv[1], "selftest"))
        return selftest();
    fprintf(stderr, "usage: %s decode HEX... | encode SEQ VOLTAGE ENABLE PACKET_SEQ | selftest\n",
            argv[0]);
    return 2;
}
