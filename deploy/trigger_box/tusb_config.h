/* TinyUSB configuration of the trigger box: device only, control endpoint only (the protocol is
 * vendor requests on endpoint 0; see protocol.h). */
#ifndef TUSB_CONFIG_H
#define TUSB_CONFIG_H

#define CFG_TUSB_RHPORT0_MODE   OPT_MODE_DEVICE
#define CFG_TUD_ENDPOINT0_SIZE  64

#define CFG_TUD_CDC     0
#define CFG_TUD_MSC     0
#define CFG_TUD_HID     0
#define CFG_TUD_MIDI    0
#define CFG_TUD_VENDOR  0   /* no vendor bulk endpoints: requests arrive in tud_vendor_control_xfer_cb */

#endif
