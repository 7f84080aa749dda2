/* USB descriptors of the trigger box: one configuration, one vendor-specific interface with no
 * endpoints (everything goes through vendor requests on endpoint 0). The serial number string
 * is the RP2040 board's unique flash id, so several boxes can be told apart (config: serial). */
#include <string.h>

#include "pico/unique_id.h"
#include "tusb.h"

#include "protocol.h"

static tusb_desc_device_t const desc_device = {
    .bLength = sizeof(tusb_desc_device_t),
    .bDescriptorType = TUSB_DESC_DEVICE,
    .bcdUSB = 0x0200,
    .bDeviceClass = 0x00,
    .bDeviceSubClass = 0x00,
    .bDeviceProtocol = 0x00,
    .bMaxPacketSize0 = CFG_TUD_ENDPOINT0_SIZE,
    .idVendor = TB_VID,
    .idProduct = TB_PID,
    .bcdDevice = 0x0100,
    .iManufacturer = 1,
    .iProduct = 2,
    .iSerialNumber = 3,
    .bNumConfigurations = 1,
};

uint8_t const *tud_descriptor_device_cb(void) { return (uint8_t const *)&desc_device; }

#define CONFIG_TOTAL_LEN (TUD_CONFIG_DESC_LEN + 9)

static uint8_t const desc_configuration[] = {
    TUD_CONFIG_DESCRIPTOR(1, 1, 0, CONFIG_TOTAL_LEN, 0x00, 100),
    /* interface 0: vendor specific, no endpoints */
    9, TUSB_DESC_INTERFACE, 0, 0, 0, TUSB_CLASS_VENDOR_SPECIFIC, 0x00, 0x00, 0,
};

uint8_t const *tud_descriptor_configuration_cb(uint8_t index) {
    (void)index;
    return desc_configuration;
}

static char const *strings[] = {"mocap-appliance", "trigger box"};
static uint16_t desc_str[32 + 1];

uint16_t const *tud_descriptor_string_cb(uint8_t index, uint16_t langid) {
    (void)langid;
    char serial[2 * PICO_UNIQUE_BOARD_ID_SIZE_BYTES + 1];
    char const *str;
    if (index == 0) {
        desc_str[1] = 0x0409;                 /* English (US) */
        desc_str[0] = (TUSB_DESC_STRING << 8) | 4;
        return desc_str;
    }
    if (index == 3) {
        pico_get_unique_board_id_string(serial, sizeof serial);
        str = serial;
    } else if (index <= 2) {
        str = strings[index - 1];
    } else {
        return NULL;
    }
    size_t n = strlen(str);
    if (n > 32) n = 32;
    for (size_t i = 0; i < n; i++) desc_str[1 + i] = (uint8_t)str[i];
    desc_str[0] = (uint16_t)((TUSB_DESC_STRING << 8) | (2 * n + 2));
    return desc_str;
}
