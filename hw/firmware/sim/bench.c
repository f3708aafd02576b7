/* The simulated bench: the firmware's ELF in simavr (libsimavr), in real time, wired to a
 * simulated Furuta rig, with the MCU's UART0 on a pseudo-terminal (libsimavrparts' uart_pty).
 *
 *   bench --elf build/furuta.elf -p g=9.81 -p Rm=8.4 ... [--link PATH] [--log CSV] [--stats JSON]
 *         [--initial hanging|upright] [--alpha-offset RAD] [--supply V] [--counts-per-rev N]
 *         [--duration S] [--rate HZ] [--rt-priority N] [--board rig|qube]
 *
 * `ctrlbox emulate --mcu` builds and starts it with the plant parameters of ctrlbox.FurutaParams
 * (all thirteen are required: the Python side is their one source).
 *
 * The rig: every 50 us of MCU time the plant takes one RK4 step with the voltage read back from
 * the driver's pins (Timer4's duty on PWM, DIR, EN; board.h), and the encoder pins get the
 * quadrature edges between the old and the new angles, spread over the step. The log has one
 * line per command the MCU's UART received ("rx", decoded here by a parser of the bench's own)
 * and per change of the driver's output ("output"), in the Python emulator's CSV columns.
 * With --board qube the firmware is the Qube-Servo 2 profile (src/board_qube.c): the bench is
 * then the Qube's SPI side instead of encoder pins and a PWM driver (see qube_* below).
 * The stats file has the bench's counters, the tick handler's time (cycles between the edges of
 * the BUSY pin) and the firmware's own counters, read from its RAM by symbol.
 *
 * Real time: the simulation is paced to the wall clock, and on a busy machine it falls behind.
 * While it is over one tick period behind, the bench sets the firmware's fw_behind (in its RAM,
 * by symbol), so that the states and heartbeats carry FURUTA_STATUS_BEHIND and the host can say
 * why states came late; it prints one line on stderr at most every WARN_EVERY_S when it fell
 * behind, and the stats file has the lag (now, worst, how often).
 *
 * Prints "listening on PTY (link PATH)" on stdout once the rig is ready; on SIGTERM or SIGINT
 * it writes the stats, removes the link and prints a summary on stderr.
 */
#include <errno.h>
#include <pthread.h>
#include <sched.h>
#include <fcntl.h>
#include <math.h>
#include <signal.h>
#include <stdbool.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/file.h>
#include <sys/ioctl.h>
#include <sys/prctl.h>
#include <sys/stat.h>
#include <termios.h>
#include <time.h>
#include <unistd.h>

#include <avr_ioport.h>
#include <avr_spi.h>
#include <avr_uart.h>
#include <sim_avr.h>
#include <sim_elf.h>
#include <sim_time.h>
#include <uart_pty.h>

#include "../src/board.h"
#include "../src/counters.h"
#include "plant.h"

/* The bench decodes the host's commands with the same generated library as the firmware. */
#define MAVLINK_COMM_NUM_BUFFERS 1
#define MAVLINK_NO_SIGNATURE_CHECK
#define MAVLINK_NO_SIGN_PACKET
#include "furuta/mavlink.h"

#define F_CPU 16000000UL
#define SUBSTEP_CYCLES 800      /* 50 us: plant step and output sampling */
#define MIN_EDGE_CYCLES 16      /* 1 us: the fastest the bench spaces two encoder edges */
#define CHUNK_CYCLES 3200       /* 200 us of MCU time between looks at the wall clock */
#define LIFT_START_S 0.010      /* a non-zero initial pendulum angle is set by hand ... */
#define LIFT_END_S 0.210        /* ... after power-up, so the encoder counts it */
#define READY_S 0.250
#define BACKLOG_BYTES 2048      /* unread output beyond this (~0.2 s of states): flushed */
#define LATE_US 1000            /* the simulation more than this behind the wall clock: late */
#define WARN_EVERY_S 5.0        /* at most one "behind real time" line on stderr this often */

/* ATmega2560 data-space addresses (datasheet, register summary). */
#define REG_TCCR4A 0xA0
#define REG_TCCR4B 0xA1
#define REG_ICR4L 0xA6
#define REG_OCR4AL 0xA8
#define REG_PINH 0x100
#define REG_DDRH 0x101
#define REG_PORTH 0x102
#define BIT_COM4A1 7

static avr_t *avr;
static elf_firmware_t fw;
static uart_pty_t pty;
static volatile sig_atomic_t stop_requested;

static plant_params_t P;
static double x[4];               /* plant state */
static double alpha0;             /* initial pendulum angle (after the lift) */
static bool lifted;
static double supply_v = 12.0, counts_per_rev = 2048.0;
static double duration_s;         /* 0: until a signal */
static double rate_hz = 250.0;    /* the firmware's tick rate, for the stats */
static int rt_priority = 10;      /* SCHED_FIFO priority of the bench's threads (0: none) */
static char scheduling[64] = "other";
static bool board_qube;           /* --board qube */
#define QUBE_FRAME 17
static struct {
    bool selected;
    int idx;
    uint8_t rx[QUBE_FRAME], tx[QUBE_FRAME];
    int32_t arm_offset, pend_offset; /* presets */
    int16_t command;                 /* 15-bit signed */
    bool amplifier;
    uint64_t frames, bad_frames;
} qube;

typedef struct {
    int32_t pos, target;
    avr_cycle_count_t spacing;
    bool active;
    avr_irq_t *a, *b;
    uint64_t edges;
} encoder_t;
static encoder_t enc[2];          /* arm, pendulum */
static const uint8_t GRAY[4] = {0, 1, 3, 2}; /* count mod 4 -> A | B << 1: A leads B upwards */

static FILE *log_file;
static double out_voltage = NAN;  /* last logged output */
static int out_enable = -1;
static uint32_t last_rx_seq;
static uint64_t rx_commands;

static avr_cycle_count_t busy_since;
static bool busy_level;
static uint64_t ticks, tick_max_cycles, last_tick_start, interval_min = UINT64_MAX, interval_max;
static uint64_t tick_hist[4096];  /* handler time in us */

static double lag_max_us, lag_now_us;
static uint64_t late_checks, backlog_flushes;
static uint64_t behind_checks;    /* looks at the clock that found the simulation a period behind */
static uint64_t behind_spells;    /* times it fell a period behind (and fw_behind was set) */
static bool behind;               /* fw_behind's value: from a period behind until within LATE_US */
static uint32_t counters_addr;    /* fw_counters in data space, 0 if not found */
static uint32_t behind_addr;      /* fw_behind in data space, 0 if not found */
static int slave_fd = -1;
static char link_path[4096];

static double now_s(void) { return (double)avr->cycle / F_CPU; }

static void die(const char *what) {
    fprintf(stderr, "bench: %s\n", what);
    exit(2);
}

/* ------------------------------------------------------------------ the driver's output */
/* What the motor gets, from the pins: sign-magnitude PWM. EN low: the bridge is off and the
 * motor coasts (no current), returned as *enable = 0 and the back-EMF as the equivalent volts. */
static double applied_voltage(int *enable, double *equivalent) {
    if (board_qube) { /* a positive command drives towards positive arm counts: -theta */
        double v = -(double)qube.command * 15.0 / 625.0;
        *enable = qube.amplifier;
        *equivalent = qube.amplifier ? v : P.km * x[2];
        return qube.amplifier ? v : 0.0;
    }
    uint8_t *d = avr->data;
    uint8_t ddrh = d[REG_DDRH], porth = d[REG_PORTH];
    bool en = (ddrh & (1 << MOTOR_EN_BIT)) && (porth & (1 << MOTOR_EN_BIT));
    bool dir = (ddrh & (1 << MOTOR_DIR_BIT)) && (porth & (1 << MOTOR_DIR_BIT));
    double duty = 0.0;
    if (ddrh & (1 << MOTOR_PWM_BIT)) { /* an input pin: the driver's pull-down holds it low */
        if (d[REG_TCCR4A] & (1 << BIT_COM4A1)) {
            int mode = ((d[REG_TCCR4B] >> 3) & 3) << 2 | (d[REG_TCCR4A] & 3);
            bool running = d[REG_TCCR4B] & 7;
            unsigned top = d[REG_ICR4L] | d[REG_ICR4L + 1] << 8;
            unsigned ocr = d[REG_OCR4AL] | d[REG_OCR4AL + 1] << 8;
            if (mode == 14 && running) /* fast PWM, TOP = ICR4: high for OCR4A + 1 counts */
                duty = (ocr >= top ? top + 1.0 : ocr + 1.0) / (top + 1.0);
            else if (mode != 14) {
                static bool warned;
                if (!warned)
                    fprintf(stderr, "bench: Timer4 in mode %d, not fast PWM (14): 0 V\n", mode);
                warned = true;
            }
        } else {
            duty = (porth >> MOTOR_PWM_BIT) & 1;
        }
    }
    double v = (dir ? -1.0 : 1.0) * duty * supply_v;
    *enable = en;
    *equivalent = en ? v : P.km * x[2]; /* no current: the terminal voltage is the back-EMF */
    return en ? v : 0.0;
}

static void log_event(const char *event, uint32_t seq, double voltage, int enable) {
    if (log_file)
        fprintf(log_file, "%.6f,%s,%u,%.9g,%d\n", now_s(), event, seq, voltage, enable);
}

/* ------------------------------------------------------------------ encoders */
/* The encoders drive their pins (push-pull): declared to simavr as an external level, which it
 * puts above the pin's pull-up. Without it, the firmware enabling its pull-ups makes simavr
 * read the pins high whatever the bench drives, and the first edges count backwards. */
static void encoder_drive(void) {
    uint8_t value = 0;
    for (int i = 0; i < 2; i++) {
        uint8_t ab = GRAY[enc[i].pos & 3];
        value |= (ab & 1) << (i ? ENC_PEND_A_BIT : ENC_ARM_A_BIT);
        value |= (ab >> 1) << (i ? ENC_PEND_B_BIT : ENC_ARM_B_BIT);
    }
    avr_ioport_external_t ext = {.name = ENC_PORT_NAME, .mask = 0, .value = value};
    ext.mask = (1 << ENC_ARM_A_BIT) | (1 << ENC_ARM_B_BIT) | (1 << ENC_PEND_A_BIT) |
               (1 << ENC_PEND_B_BIT);
    avr_ioctl(avr, AVR_IOCTL_IOPORT_SET_EXTERNAL(ENC_PORT_NAME), &ext);
}

static void encoder_step(encoder_t *e) {
    e->pos += e->target > e->pos ? 1 : -1;
    uint8_t ab = GRAY[e->pos & 3];
    encoder_drive();
    avr_raise_irq(e->a, ab & 1); /* one channel changes per step; the other raise is a no-op */
    avr_raise_irq(e->b, ab >> 1);
    e->edges++;
}

static avr_cycle_count_t encoder_edge(avr_t *a, avr_cycle_count_t when, void *param) {
    (void)a;
    encoder_t *e = param;
    if (e->pos != e->target)
        encoder_step(e);
    if (e->pos == e->target) {
        e->active = false;
        return 0;
    }
    return when + e->spacing;
}

static void encoder_follow(encoder_t *e, double angle) {
    e->target = (int32_t)lround(angle * counts_per_rev / (2 * M_PI));
    int64_t delta = llabs((int64_t)e->target - e->pos);
    if (delta == 0)
        return;
    /* Spread the edges over the step, as a turning shaft does, not in one burst. */
    avr_cycle_count_t spacing = SUBSTEP_CYCLES / delta;
    e->spacing = spacing < MIN_EDGE_CYCLES ? MIN_EDGE_CYCLES : spacing;
    if (!e->active) {
        e->active = true;
        avr_cycle_timer_register(avr, 1, encoder_edge, e);
    }
}

/* ------------------------------------------------------------------ the Qube's SPI side */
/* The Qube-Servo 2 as src/board_qube.c reads Quanser's frame (see there): it counts both
 * encoders itself (24 bits, presettable), answers the module id 777, and drives its amplifier
 * with the 15-bit command at 625 counts for 15 V. Its directions are the ones that file deduces
 * from Quanser's examples: arm counts = -theta, pendulum counts = +alpha, and a positive command
 * turns the arm towards positive counts. Modelled from the same reading as the firmware, this
 * checks the firmware's frame handling and timing, not that reading. */

static int32_t qube_counts(double angle, double sign, int32_t offset) {
    return (int32_t)lround(sign * angle * counts_per_rev / (2 * M_PI)) + offset;
}

static void qube_put24(uint8_t *b, int32_t v) {
    b[0] = (v >> 16) & 0xFF;
    b[1] = (v >> 8) & 0xFF;
    b[2] = v & 0xFF;
}

static void qube_select(avr_irq_t *irq, uint32_t value, void *param) {
    (void)irq;
    (void)param;
    bool selected = !(value & 1);
    if (selected == qube.selected)
        return;
    qube.selected = selected;
    if (selected) { /* the frame's answer: what the Qube holds at this instant */
        qube.idx = 0;
        memset(qube.tx, 0, sizeof(qube.tx));
        qube.tx[0] = 777 >> 8;
        qube.tx[1] = 777 & 0xFF;
        qube_put24(&qube.tx[2], qube_counts(x[0], -1.0, qube.arm_offset));
        qube_put24(&qube.tx[5], qube_counts(x[1], 1.0, qube.pend_offset));
        return;
    }
    if (qube.idx != QUBE_FRAME || qube.rx[0] != 1) {
        qube.bad_frames++;
        return;
    }
    qube.frames++;
    uint8_t mask = qube.rx[2];
    if (mask & 0x60) { /* presets: the counts read the preset value from now on */
        int32_t arm = (int32_t)qube.rx[9] << 16 | qube.rx[10] << 8 | qube.rx[11];
        int32_t pend = (int32_t)qube.rx[12] << 16 | qube.rx[13] << 8 | qube.rx[14];
        qube.arm_offset = arm - qube_counts(x[0], -1.0, 0);
        qube.pend_offset = pend - qube_counts(x[1], 1.0, 0);
    }
    if (mask & 0x03) {
        uint16_t word = (uint16_t)qube.rx[15] << 8 | qube.rx[16];
        qube.amplifier = word & 0x8000;
        qube.command = (int16_t)((word & 0x7FFF) << 1) >> 1; /* sign-extend 15 bits */
    }
}

/* simavr 1.6's ATmega2560 core leaves its SPI unnamed (0); later versions call it '0'. */
static avr_irq_t *spi_irq(int which) {
    avr_irq_t *irq = avr_io_getirq(avr, AVR_IOCTL_SPI_GETIRQ('0'), which);
    return irq ? irq : avr_io_getirq(avr, AVR_IOCTL_SPI_GETIRQ(0), which);
}

static void qube_spi_byte(avr_irq_t *irq, uint32_t value, void *param) {
    (void)irq;
    (void)param;
    if (!qube.selected) {
        qube.bad_frames++; /* a byte with the chip select high: the Qube would not see it */
        return;
    }
    uint8_t reply = qube.idx < QUBE_FRAME ? qube.tx[qube.idx] : 0;
    if (qube.idx < QUBE_FRAME)
        qube.rx[qube.idx] = (uint8_t)value;
    qube.idx++;
    avr_raise_irq(spi_irq(SPI_IRQ_INPUT), reply);
}

/* ------------------------------------------------------------------ the plant */
static avr_cycle_count_t plant_step(avr_t *a, avr_cycle_count_t when, void *param) {
    (void)a;
    (void)param;
    int enable;
    double equivalent;
    double v = applied_voltage(&enable, &equivalent);
    if (v != out_voltage || enable != out_enable) {
        log_event("output", last_rx_seq, v, enable);
        out_voltage = v;
        out_enable = enable;
    }
    double t = now_s(), h = (double)SUBSTEP_CYCLES / F_CPU;
    if (!lifted) { /* held by hand, moved smoothly from hanging to alpha0, then let go */
        double s = (t - LIFT_START_S) / (LIFT_END_S - LIFT_START_S);
        s = s < 0 ? 0 : s > 1 ? 1 : s;
        x[0] = x[2] = x[3] = 0.0;
        x[1] = alpha0 * s * s * (3 - 2 * s);
        if (t >= LIFT_END_S) {
            x[1] = alpha0;
            lifted = true;
        }
    } else {
        plant_rk4(&P, x, equivalent, h);
    }
    if (!board_qube) { /* the Qube counts by itself, read at each frame */
        encoder_follow(&enc[0], x[0]);
        encoder_follow(&enc[1], x[1]);
    }
    return when + SUBSTEP_CYCLES;
}

/* ------------------------------------------------------------------ watching the MCU */
static void busy_pin(avr_irq_t *irq, uint32_t value, void *param) {
    (void)irq;
    (void)param;
    bool level = value & 1;
    if (level == busy_level)
        return;
    busy_level = level;
    if (level) {
        busy_since = avr->cycle;
        if (ticks) {
            uint64_t interval = avr->cycle - last_tick_start;
            interval_min = interval < interval_min ? interval : interval_min;
            interval_max = interval > interval_max ? interval : interval_max;
        }
        last_tick_start = avr->cycle;
        ticks++;
    } else {
        uint64_t cycles = avr->cycle - busy_since;
        tick_max_cycles = cycles > tick_max_cycles ? cycles : tick_max_cycles;
        uint64_t us = cycles * 1000000 / F_CPU;
        tick_hist[us < 4095 ? us : 4095]++;
    }
}

static void uart_byte_in(avr_irq_t *irq, uint32_t value, void *param) {
    (void)irq;
    (void)param;
    static mavlink_message_t msg;
    static mavlink_status_t st;
    if (mavlink_frame_char_buffer(&msg, &st, (uint8_t)value, &msg, NULL) != MAVLINK_FRAMING_OK)
        return;
    if (msg.msgid == MAVLINK_MSG_ID_FURUTA_COMMAND) {
        mavlink_furuta_command_t cmd;
        mavlink_msg_furuta_command_decode(&msg, &cmd);
        last_rx_seq = cmd.seq;
        rx_commands++;
        log_event("rx", cmd.seq, cmd.voltage, cmd.enable);
    }
}

/* ------------------------------------------------------------------ stats */
static double tick_percentile(double q) {
    uint64_t total = 0, seen = 0;
    for (int i = 0; i < 4096; i++)
        total += tick_hist[i];
    if (!total)
        return 0;
    for (int i = 0; i < 4096; i++) {
        seen += tick_hist[i];
        if (seen >= q * total)
            return i;
    }
    return 4095;
}

static void write_stats(const char *path) {
    if (!path)
        return;
    char partial[4200];
    snprintf(partial, sizeof(partial), "%s.partial", path);
    FILE *f = fopen(partial, "w");
    if (!f)
        return;
    fprintf(f, "{\"device_time_s\": %.6f, \"ticks\": %llu, \"tick_max_cycles\": %llu, ", now_s(),
            (unsigned long long)ticks, (unsigned long long)tick_max_cycles);
    fprintf(f, "\"tick_max_us\": %.3f, \"tick_p99_us\": %.0f, ",
            (double)tick_max_cycles * 1e6 / F_CPU, tick_percentile(0.99));
    fprintf(f, "\"tick_interval_min_us\": %.3f, \"tick_interval_max_us\": %.3f, ",
            ticks > 1 ? (double)interval_min * 1e6 / F_CPU : 0.0,
            (double)interval_max * 1e6 / F_CPU);
    fprintf(f, "\"period_cycles\": %.0f, ", F_CPU / rate_hz);
    fprintf(f, "\"realtime_lag_max_us\": %.1f, \"realtime_late\": %llu, ", lag_max_us,
            (unsigned long long)late_checks);
    fprintf(f, "\"realtime_lag_us\": %.1f, \"realtime_behind\": %llu, ", lag_now_us,
            (unsigned long long)behind_checks);
    fprintf(f, "\"realtime_behind_spells\": %llu, \"behind_flag\": %d, ",
            (unsigned long long)behind_spells, behind ? 1 : 0);
    fprintf(f, "\"scheduling\": \"%s\", ", scheduling);
    fprintf(f, "\"backlog_flushes\": %llu, \"rx_commands\": %llu, ",
            (unsigned long long)backlog_flushes, (unsigned long long)rx_commands);
    fprintf(f, "\"board\": \"%s\", \"qube_frames\": %llu, \"qube_bad_frames\": %llu, ",
            board_qube ? "qube" : "rig", (unsigned long long)qube.frames,
            (unsigned long long)qube.bad_frames);
    fprintf(f, "\"encoder_edges\": [%llu, %llu], \"firmware\": {",
            (unsigned long long)enc[0].edges, (unsigned long long)enc[1].edges);
    static const char *names[] = {FW_COUNTER_NAMES};
    for (size_t i = 0; i < sizeof(names) / sizeof(names[0]); i++) {
        uint32_t v = 0;
        if (counters_addr)
            memcpy(&v, avr->data + counters_addr + 4 * i, 4);
        fprintf(f, "%s\"%s\": %u", i ? ", " : "", names[i], v);
    }
    fprintf(f, "}}\n");
    fclose(f);
    rename(partial, path);
}

/* ------------------------------------------------------------------ the pseudo-terminal */
/* simavr and uart_pty narrate on stdout; ours carries one line for the parent: while they
 * talk, stdout is stderr. */
static int quiet_stdout(void) {
    fflush(stdout);
    int saved = dup(1);
    dup2(2, 1);
    return saved;
}

static void restore_stdout(int saved) {
    fflush(stdout);
    dup2(saved, 1);
    close(saved);
}

static void make_link(const char *target) {
    char partial[4200];
    snprintf(partial, sizeof(partial), "%s.%d.tmp", link_path, (int)getpid());
    unlink(partial);
    if (symlink(target, partial) != 0 || rename(partial, link_path) != 0) {
        fprintf(stderr, "bench: cannot link %s to %s: %s\n", link_path, target, strerror(errno));
        exit(1);
    }
}

static void remove_link_if_ours(const char *path, const char *target) {
    char buf[4096];
    ssize_t n = readlink(path, buf, sizeof(buf) - 1);
    if (n > 0) {
        buf[n] = 0;
        if (!strcmp(buf, target))
            unlink(path);
    }
}

static void trim_backlog(void) {
    int unread = 0;
    if (ioctl(slave_fd, FIONREAD, &unread) == 0 && unread > BACKLOG_BYTES) {
        tcflush(slave_fd, TCIFLUSH); /* nobody reads: a device's small buffer loses old bytes */
        backlog_flushes++;
    }
}

/* ------------------------------------------------------------------ main */
/* The rate-limited line on stderr: the window's count of falls a tick period behind the wall
 * clock, and the worst lag in it (nothing when it did not fall behind). */
static void warn_behind(uint64_t spells, double window_s, double worst_us, double period_us) {
    if (!spells)
        return;
    fprintf(stderr,
            "mcu bench: fell behind real time %llu time(s) in %.1f s, by up to %.1f ms (the tick "
            "period is %.1f ms): its states reach the host late (CPU busy?)\n",
            (unsigned long long)spells, window_s, worst_us / 1e3, period_us / 1e3);
}

static void on_signal(int sig) {
    (void)sig;
    stop_requested = 1;
}

static void no_sleep(avr_t *a, avr_cycle_count_t how_long) {
    (void)a;
    (void)how_long; /* the main loop paces the simulation to the wall clock itself */
}

static double wall_s(const struct timespec *t0) {
    struct timespec t;
    clock_gettime(CLOCK_MONOTONIC, &t);
    return (t.tv_sec - t0->tv_sec) + (t.tv_nsec - t0->tv_nsec) * 1e-9;
}

static void set_param(const char *kv) {
    static const char *names[] = {"g",  "Rm", "km", "Dr", "Dp", "Mp", "Lp",
                                  "Lr", "Jr", "Jp", "Cr", "Cp", "coulomb_speed"};
    double *fields[] = {&P.g,  &P.Rm, &P.km, &P.Dr, &P.Dp, &P.Mp,           &P.Lp,
                        &P.Lr, &P.Jr, &P.Jp, &P.Cr, &P.Cp, &P.coulomb_speed};
    const char *eq = strchr(kv, '=');
    for (size_t i = 0; eq && i < sizeof names / sizeof names[0]; i++) {
        if (strlen(names[i]) == (size_t)(eq - kv) && !strncmp(kv, names[i], eq - kv)) {
            char *end;
            *fields[i] = strtod(eq + 1, &end);
            if (*end || !isfinite(*fields[i]))
                break;
            return;
        }
    }
    fprintf(stderr, "bench: bad plant parameter %s (want NAME=NUMBER, NAME one of g Rm km Dr Dp "
                    "Mp Lp Lr Jr Jp Cr Cp coulomb_speed)\n", kv);
    exit(2);
}

int main(int argc, char **argv) {
    const char *elf = NULL, *log_path = NULL, *stats_path = NULL, *initial = "hanging";
    double alpha_offset = 0.0;
    int params_given = 0;
    for (int i = 1; i < argc; i++) {
        const char *a = argv[i], *v = i + 1 < argc ? argv[i + 1] : NULL;
        if (!v)
            die("every option takes a value (see the comment at the top of sim/bench.c)");
        i++;
        if (!strcmp(a, "--elf")) elf = v;
        else if (!strcmp(a, "--link")) snprintf(link_path, sizeof(link_path), "%s", v);
        else if (!strcmp(a, "--log")) log_path = v;
        else if (!strcmp(a, "--stats")) stats_path = v;
        else if (!strcmp(a, "--initial")) initial = v;
        else if (!strcmp(a, "--alpha-offset")) alpha_offset = atof(v);
        else if (!strcmp(a, "--supply")) supply_v = atof(v);
        else if (!strcmp(a, "--counts-per-rev")) counts_per_rev = atof(v);
        else if (!strcmp(a, "--duration")) duration_s = atof(v);
        else if (!strcmp(a, "--rate")) rate_hz = atof(v);
        else if (!strcmp(a, "--rt-priority")) rt_priority = atoi(v);
        else if (!strcmp(a, "--board")) {
            if (strcmp(v, "rig") && strcmp(v, "qube"))
                die("--board must be rig or qube");
            board_qube = !strcmp(v, "qube");
        }
        else if (!strcmp(a, "-p")) { set_param(v); params_given++; }
        else { fprintf(stderr, "bench: unknown option %s\n", a); return 2; }
    }
    if (!elf)
        die("--elf FILE is required");
    if (params_given < 13)
        die("all thirteen plant parameters are required (-p g=... -p Rm=... ...; ctrlbox "
            "emulate --mcu passes them from FurutaParams)");
    if (strcmp(initial, "hanging") && strcmp(initial, "upright"))
        die("--initial must be hanging or upright");
    if (!(supply_v > 0) || !(counts_per_rev >= 1) || !(rate_hz > 0))
        die("--supply, --counts-per-rev and --rate must be positive");
    alpha0 = (strcmp(initial, "upright") ? 0.0 : M_PI) + alpha_offset;

    /* A real MCU has its own silicon; the simulated one shares a machine with its host and,
     * often, with trainings. Under the normal scheduler it wakes up to ms late when the machine
     * is busy (10 % of its 200 us pacing sleeps on 2 loaded cores), so it asks for SCHED_FIFO:
     * it sleeps most of the time (about 10 % of one core), and the kernel caps real-time tasks
     * at 95 % of the CPU anyway. Without the permission it runs as it is, and says so. Set
     * before uart_pty's thread is created, which inherits it. */
    if (rt_priority > 0) {
        struct sched_param sp = {.sched_priority = rt_priority};
        if (sched_setscheduler(0, SCHED_FIFO, &sp) == 0)
            snprintf(scheduling, sizeof(scheduling), "fifo %d", rt_priority);
        else
            snprintf(scheduling, sizeof(scheduling), "other (no SCHED_FIFO: %s)", strerror(errno));
    }
    int saved = quiet_stdout(); /* simavr and uart_pty narrate on stdout, ours is for one line */
    if (elf_read_firmware(elf, &fw) != 0) {
        fprintf(stderr, "bench: cannot read the firmware %s\n", elf);
        return 1;
    }
    avr = avr_make_mcu_by_name("atmega2560");
    if (!avr)
        die("this simavr has no atmega2560 core");
    avr_init(avr);
    avr->log = LOG_WARNING;
    fw.frequency = F_CPU;
    avr_load_firmware(avr, &fw);
    avr->frequency = F_CPU;
    avr->sleep = no_sleep;
    for (uint32_t i = 0; i < fw.symbolcount; i++) {
        if (!strcmp(fw.symbol[i]->symbol, "fw_counters"))
            counters_addr = fw.symbol[i]->addr & 0xFFFF; /* data space is at 0x800000 in ELF */
        if (!strcmp(fw.symbol[i]->symbol, "fw_behind"))
            behind_addr = fw.symbol[i]->addr & 0xFFFF;
    }
    if (!counters_addr)
        fprintf(stderr, "bench: no fw_counters in %s: the firmware's counters are not reported\n",
                elf);
    if (!behind_addr)
        fprintf(stderr, "bench: no fw_behind in %s: its states cannot say the bench is behind\n",
                elf);

    /* The UART on a pseudo-terminal; the bench polls nothing, so no sleeping in UCSR0A reads. */
    uart_pty_init(avr, &pty);
    uart_pty_connect(&pty, '0');
    uint32_t flags = 0;
    avr_ioctl(avr, AVR_IOCTL_UART_GET_FLAGS('0'), &flags);
    flags &= ~(AVR_UART_FLAG_POLL_SLEEP | AVR_UART_FLAG_STDIO);
    avr_ioctl(avr, AVR_IOCTL_UART_SET_FLAGS('0'), &flags);
    const char *slave = pty.port[0].slavename;
    if (!slave[0])
        die("uart_pty could not open a pseudo-terminal");
    /* Hold the slave open: FIONREAD and flushing for trim_backlog, and the lock that marks the
     * link as a live emulator's, as the Python emulator does. */
    slave_fd = open(slave, O_RDWR | O_NOCTTY | O_NONBLOCK);
    if (slave_fd < 0)
        die("cannot open the pseudo-terminal's slave");
    struct termios tio;
    if (tcgetattr(slave_fd, &tio) == 0) {
        cfmakeraw(&tio);
        tcsetattr(slave_fd, TCSANOW, &tio);
    }
    flock(slave_fd, LOCK_EX | LOCK_NB);

    avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_INPUT),
                            uart_byte_in, NULL);
    avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ(BUSY_PORT_NAME), BUSY_BIT),
                            busy_pin, NULL);
    if (board_qube) {
        if (!spi_irq(SPI_IRQ_OUTPUT))
            die("this simavr's atmega2560 has no SPI to attach the Qube to");
        avr_irq_register_notify(spi_irq(SPI_IRQ_OUTPUT), qube_spi_byte, NULL);
        avr_irq_register_notify(
            avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ(QUBE_CS_PORT_NAME), QUBE_CS_BIT),
            qube_select, NULL);
    } else {
        avr_irq_t *port = avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ(ENC_PORT_NAME), 0);
        enc[0].a = port + ENC_ARM_A_BIT;
        enc[0].b = port + ENC_ARM_B_BIT;
        enc[1].a = port + ENC_PEND_A_BIT;
        enc[1].b = port + ENC_PEND_B_BIT;
        encoder_drive(); /* count 0: both channels low */
        for (int i = 0; i < 2; i++) {
            avr_raise_irq(enc[i].a, 0);
            avr_raise_irq(enc[i].b, 0);
        }
    }
    if (log_path) {
        bool fresh = access(log_path, F_OK) != 0;
        log_file = fopen(log_path, "a");
        if (!log_file) {
            fprintf(stderr, "bench: cannot open the log %s: %s\n", log_path, strerror(errno));
            return 1;
        }
        if (fresh)
            fprintf(log_file, "device_time_s,event,seq,voltage,enable\n");
    }
    lifted = alpha0 == 0.0;
    avr_cycle_timer_register(avr, SUBSTEP_CYCLES, plant_step, NULL);

    struct sigaction sa = {0};
    sa.sa_handler = on_signal;
    sigaction(SIGTERM, &sa, NULL);
    sigaction(SIGINT, &sa, NULL);
    prctl(PR_SET_TIMERSLACK, 1000UL); /* 1 us: the pacing sleeps are short */

    struct timespec t0;
    clock_gettime(CLOCK_MONOTONIC, &t0);
    bool ready = false;
    double next_stats = 1.0, next_trim = 0.0, next_flush = 0.0;
    double next_warn = 0.0, window_start = 0.0, window_worst_us = 0.0; /* the "behind" line */
    uint64_t window_spells = 0;
    const double period_us = 1e6 / rate_hz;
    int state = cpu_Running;
    const char *why = "stopped";
    while (!stop_requested) {
        avr_cycle_count_t until = avr->cycle + CHUNK_CYCLES;
        while (avr->cycle < until) {
            state = avr_run(avr);
            if (state == cpu_Done || state == cpu_Crashed)
                break;
        }
        if (state == cpu_Done || state == cpu_Crashed) {
            why = state == cpu_Crashed ? "the MCU crashed" : "the MCU stopped (sleep with "
                                                             "interrupts off)";
            break;
        }
        double sim = now_s(), wall = wall_s(&t0);
        if (sim > wall) {
            struct timespec until_ts = t0;
            long long ns = (long long)(sim * 1e9) + t0.tv_nsec;
            until_ts.tv_sec = t0.tv_sec + ns / 1000000000LL;
            until_ts.tv_nsec = ns % 1000000000LL;
            clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, &until_ts, NULL);
        } else {
            double lag_us = (wall - sim) * 1e6;
            lag_max_us = lag_us > lag_max_us ? lag_us : lag_max_us;
            late_checks += lag_us > LATE_US;
        }
        lag_now_us = sim < wall ? (wall - sim) * 1e6 : 0.0;
        if (ready) { /* fw_behind: set a period behind, cleared once within LATE_US again */
            bool was = behind;
            if (lag_now_us > period_us) {
                behind_checks++;
                behind = true;
            } else if (lag_now_us < LATE_US) {
                behind = false;
            }
            if (behind && !was) {
                behind_spells++;
                window_spells++;
            }
            if (behind_addr)
                avr->data[behind_addr] = behind;
            window_worst_us = lag_now_us > window_worst_us ? lag_now_us : window_worst_us;
            if (wall >= next_warn) { /* windows of WARN_EVERY_S: a line if it fell behind */
                warn_behind(window_spells, wall - window_start, window_worst_us, period_us);
                next_warn = wall + WARN_EVERY_S;
                window_start = wall;
                window_spells = 0;
                window_worst_us = 0.0;
            }
        }
        if (!ready && sim >= READY_S) {
            restore_stdout(saved);
            if (link_path[0])
                make_link(slave);
            printf("listening on %s", slave);
            if (link_path[0])
                printf(" (link %s)", link_path);
            printf("\n");
            fflush(stdout);
            ready = true;
            lag_max_us = 0; /* from here on a host can notice */
            late_checks = 0;
            window_start = wall;
            next_warn = wall + WARN_EVERY_S;
        }
        if (sim >= next_trim) {
            trim_backlog();
            next_trim = sim + 0.01;
        }
        if (sim >= next_flush && log_file) {
            fflush(log_file);
            next_flush = sim + 0.1;
        }
        if (sim >= next_stats) {
            write_stats(stats_path);
            next_stats = sim + 1.0;
        }
        if (duration_s > 0 && sim >= duration_s) {
            why = "disconnected";
            break;
        }
    }
    if (ready) /* the last, unfinished window */
        warn_behind(window_spells, wall_s(&t0) - window_start, window_worst_us, period_us);
    write_stats(stats_path);
    if (log_file)
        fclose(log_file);
    if (link_path[0])
        remove_link_if_ours(link_path, slave);
    remove_link_if_ours("/tmp/simavr-uart0", slave); /* uart_pty's own link */
    /* Not uart_pty_stop(): it ends the pty thread with a SIGINT that the thread misses when it
     * is not inside select() at that instant, and then spins on the closed descriptors forever.
     * select() and read() are cancellation points, so cancelling ends it wherever it is. */
    pthread_cancel(pty.thread);
    pthread_join(pty.thread, NULL);
    close(pty.port[0].s);
    if (!strcmp(why, "disconnected"))
        fprintf(stderr, "disconnected after %g s, as a pulled cable\n", duration_s);
    else if (strcmp(why, "stopped"))
        fprintf(stderr, "bench: %s at %.6f s\n", why, now_s());
    fprintf(stderr,
            "mcu bench: %.3f s simulated, %llu ticks, tick handler max %.1f us (p99 %.0f us) of "
            "%.0f us, tick interval %.1f..%.1f us, %llu commands received, lag behind real time "
            "max %.0f us (%llu times over %d us, %llu times over a period), %llu backlog "
            "flushes, scheduling %s\n",
            now_s(), (unsigned long long)ticks, (double)tick_max_cycles * 1e6 / F_CPU,
            tick_percentile(0.99), 1e6 / rate_hz, ticks > 1 ? interval_min * 1e6 / F_CPU : 0.0,
            interval_max * 1e6 / F_CPU, (unsigned long long)rx_commands, lag_max_us,
            (unsigned long long)late_checks, LATE_US, (unsigned long long)behind_spells,
            (unsigned long long)backlog_flushes,
            scheduling);
    return state == cpu_Crashed ? 1 : 0;
}
