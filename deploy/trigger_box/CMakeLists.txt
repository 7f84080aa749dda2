# Trigger box firmware for an RP2040 board (Raspberry Pi Pico or any RP2040 with USB).
# Build with the Pico SDK (https://github.com/raspberrypi/pico-sdk, 1.5 or 2.x):
#   export PICO_SDK_PATH=/path/to/pico-sdk
#   cmake -B build -S . && cmake --build build       # -> build/trigger_box.uf2
cmake_minimum_required(VERSION 3.13)
include($ENV{PICO_SDK_PATH}/external/pico_sdk_import.cmake)
project(trigger_box C CXX ASM)
set(CMAKE_C_STANDARD 11)
pico_sdk_init()

add_executable(trigger_box main.c usb_descriptors.c)
target_include_directories(trigger_box PRIVATE ${CMAKE_CURRENT_LIST_DIR})
target_link_libraries(trigger_box PRIVATE pico_stdlib pico_unique_id hardware_timer hardware_gpio
                      tinyusb_device tinyusb_board)
pico_add_extra_outputs(trigger_box)
