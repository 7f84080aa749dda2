/* Trigger box USB protocol, version 1 -- the same table as appliance/capture/trigger_box.py.
 *
 * Vendor requests on endpoint 0, recipient device, little-endian integers:
 *   0x01 SET_RATE        OUT  <u32 rate_mhz> <u16 pulse_us>     1 Hz..1 kHz, pulse < period
 *   0x02 START           OUT  wValue=1 keeps the count          first pulse 1 ms later
 *   0x03 STOP            OUT
 *   0x04 GET_COUNTER     IN   <u64 count>
 *   0x05 GET_LAST_PULSE  IN   <u64 count> <u64 t_pulse_us> <u64 t_now_us>
 *   0x06 GET_INFO        IN   "MCTB" <u8 version> <u8 running> <u32 rate_mhz> <u16 pulse_us>
 * Anything else, or a value out of range, is answered with a STALL.
 */
#ifndef TRIGGER_BOX_PROTOCOL_H
#define TRIGGER_BOX_PROTOCOL_H

#define TB_VID 0x1209   /* pid.codes; 0x0001 is its test PID: use your own for a product */
#define TB_PID 0x0001
#define TB_PROTOCOL_VERSION 1

enum {
    TB_SET_RATE = 0x01,
    TB_START = 0x02,
    TB_STOP = 0x03,
    TB_GET_COUNTER = 0x04,
    TB_GET_LAST_PULSE = 0x05,
    TB_GET_INFO = 0x06,
};

#define TB_MIN_RATE_MHZ 1000u
#define TB_MAX_RATE_MHZ 1000000u

#endif
