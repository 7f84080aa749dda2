/* Trigger box firmware (RP2040): a pulse train on TRIGGER_PIN for every camera's trigger input,
 * counted and timestamped, driven over USB vendor requests (protocol.h).
 *
 * Timing: pulses are scheduled on absolute times of the RP2040's 1 MHz system timer
 * (time_us_64, microseconds since boot) with a hardware alarm, so the period does not drift
 * with interrupt latency: pulse n of a run fires at t_first + n * period (period in
 * nanoseconds internally, so non-integer-microsecond rates such as 29.97 Hz stay exact on
 * average). The alarm IRQ raises the pin, bumps the count and records the pulse's time (both
 * read together by GET_LAST_PULSE with interrupts off), then a second alarm lowers the pin
 * pulse_us later. LED_PIN blinks at the pulse rate while running.
 */
#include <string.h>

#include "hardware/gpio.h"
#include "hardware/sync.h"
#include "hardware/timer.h"
#include "pico/stdlib.h"
#include "tusb.h"

#include "protocol.h"

#define TRIGGER_PIN 2          /* GP2 -> line driver / opto -> camera trigger inputs */
#define LED_PIN PICO_DEFAULT_LED_PIN
#define ALARM_PULSE 0
#define ALARM_LOW 1

static volatile uint32_t rate_mhz = 30000;   /* 30 Hz */
static volatile uint16_t pulse_us = 1000;
static volatile bool running = false;
static volatile uint64_t count = 0;
static volatile uint64_t t_last_pulse_us = 0;
static uint64_t t_first_ns = 0;               /* pulse 0 of this run, ns since boot */
static uint64_t n_in_run = 0;                 /* pulses fired since the last (re)schedule */
static uint64_t period_ns = 33333333;

static uint64_t pulse_time_us(uint64_t n) { return (t_first_ns + n * period_ns) / 1000u; }

static void on_low(uint alarm) {
    (void)alarm;
    gpio_put(TRIGGER_PIN, 0);
}

static void on_pulse(uint alarm) {
    (void)alarm;
    if (!running) return;
    gpio_put(TRIGGER_PIN, 1);
    uint64_t now = time_us_64();
    count++;
    t_last_pulse_us = now;
    gpio_put(LED_PIN, (count & 1) != 0);
    hardware_alarm_set_target(ALARM_LOW, from_us_since_boot(now + pulse_us));
    n_in_run++;
    uint64_t next = pulse_time_us(n_in_run);
    while (next <= time_us_64() + 2) {        /* late (should not happen): skip, never burst */
        n_in_run++;
        next = pulse_time_us(n_in_run);
    }
    hardware_alarm_set_target(ALARM_PULSE, from_us_since_boot(next));
}

static void schedule_from(uint64_t t_us) {
    period_ns = 1000000000000ull / rate_mhz;
    t_first_ns = t_us * 1000u;
    n_in_run = 0;
    hardware_alarm_set_target(ALARM_PULSE, from_us_since_boot(t_us));
}

static void start(bool keep_count) {
    uint32_t irq = save_and_disable_interrupts();
    if (!keep_count) {
        count = 0;
        t_last_pulse_us = 0;
    }
    running = true;
    restore_interrupts(irq);
    schedule_from(time_us_64() + 1000);
}

static void stop(void) {
    running = false;
    hardware_alarm_cancel(ALARM_PULSE);
    gpio_put(TRIGGER_PIN, 0);
    gpio_put(LED_PIN, 0);
}

static void put_u16(uint8_t *p, uint16_t v) { p[0] = v; p[1] = v >> 8; }
static void put_u32(uint8_t *p, uint32_t v) { for (int i = 0; i < 4; i++) p[i] = v >> (8 * i); }
static void put_u64(uint8_t *p, uint64_t v) { for (int i = 0; i < 8; i++) p[i] = v >> (8 * i); }
static uint32_t get_u32(const uint8_t *p) { return p[0] | p[1] << 8 | p[2] << 16 | (uint32_t)p[3] << 24; }
static uint16_t get_u16(const uint8_t *p) { return p[0] | p[1] << 8; }

static uint8_t reply[24];
static uint8_t request_data[8];

/* TinyUSB: vendor requests addressed to the device (no vendor endpoints needed). */
bool tud_vendor_control_xfer_cb(uint8_t rhport, uint8_t stage, tusb_control_request_t const *req) {
    if (req->bmRequestType_bit.type != TUSB_REQ_TYPE_VENDOR) return false;
    bool in = req->bmRequestType_bit.direction == TUSB_DIR_IN;
    if (stage == CONTROL_STAGE_SETUP) {
        switch (req->bRequest) {
        case TB_SET_RATE:
            if (in || req->wLength != 6) return false;
            return tud_control_xfer(rhport, req, request_data, 6);
        case TB_START:
            if (in) return false;
            start(req->wValue == 1);
            return tud_control_status(rhport, req);
        case TB_STOP:
            if (in) return false;
            stop();
            return tud_control_status(rhport, req);
        case TB_GET_COUNTER: {
            if (!in || req->wLength < 8) return false;
            put_u64(reply, count);
            return tud_control_xfer(rhport, req, reply, 8);
        }
        case TB_GET_LAST_PULSE: {
            if (!in || req->wLength < 24) return false;
            uint32_t irq = save_and_disable_interrupts();
            uint64_t c = count, t = t_last_pulse_us, now = time_us_64();
            restore_interrupts(irq);
            put_u64(reply, c);
            put_u64(reply + 8, t);
            put_u64(reply + 16, now);
            return tud_control_xfer(rhport, req, reply, 24);
        }
        case TB_GET_INFO:
            if (!in || req->wLength < 12) return false;
            memcpy(reply, "MCTB", 4);
            reply[4] = TB_PROTOCOL_VERSION;
            reply[5] = running ? 1 : 0;
            put_u32(reply + 6, rate_mhz);
            put_u16(reply + 10, pulse_us);
            return tud_control_xfer(rhport, req, reply, 12);
        default:
            return false;                     /* STALL */
        }
    }
    if (stage == CONTROL_STAGE_DATA && req->bRequest == TB_SET_RATE) {
        uint32_t r = get_u32(request_data);
        uint16_t w = get_u16(request_data + 4);
        if (r < TB_MIN_RATE_MHZ || r > TB_MAX_RATE_MHZ || w == 0 || (uint64_t)w * r >= 1000000000ull)
            return false;                     /* out of range: STALL */
        uint32_t irq = save_and_disable_interrupts();
        rate_mhz = r;
        pulse_us = w;
        restore_interrupts(irq);
        if (running) {                        /* the new rate from the next pulse on */
            uint64_t next = t_last_pulse_us + (uint64_t)(1000000000ull / r);
            schedule_from(next > time_us_64() + 2 ? next : time_us_64() + 2);
        }
        return true;
    }
    return true;
}

int main(void) {
    gpio_init(TRIGGER_PIN);
    gpio_set_dir(TRIGGER_PIN, GPIO_OUT);
    gpio_put(TRIGGER_PIN, 0);
    gpio_init(LED_PIN);
    gpio_set_dir(LED_PIN, GPIO_OUT);
    hardware_alarm_claim(ALARM_PULSE);
    hardware_alarm_claim(ALARM_LOW);
    hardware_alarm_set_callback(ALARM_PULSE, on_pulse);
    hardware_alarm_set_callback(ALARM_LOW, on_low);
    tusb_init();
    while (true) {
        tud_task();
    }
}
