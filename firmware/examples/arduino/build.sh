#!/bin/sh
# Compile and link the Arduino sketch against Debian's Arduino AVR core (package
# arduino-core-avr) without the IDE: a check that the sketch builds, and its size.
# Usage: firmware/examples/arduino/build.sh OUTDIR   (after `make firmware-arduino`)
set -eu
A=/usr/share/arduino/hardware/arduino/avr
OUT=${1:-build/arduino/out}
SK=build/arduino/car
[ -d "$A/cores/arduino" ] || { echo "build.sh: needs the arduino-core-avr package ($A)" >&2; exit 2; }
mkdir -p "$OUT/core"
F="-mmcu=atmega328p -DF_CPU=16000000L -DARDUINO=10807 -DARDUINO_AVR_UNO -DARDUINO_ARCH_AVR -Os \
 -ffunction-sections -fdata-sections -I$A/cores/arduino -I$A/variants/standard \
 -I$A/libraries/EEPROM/src"
CXX="-std=gnu++11 -fno-exceptions -fno-threadsafe-statics"
for f in "$SK"/*.c; do
  avr-gcc $F -std=c99 -Wall -Wextra -Werror -c "$f" -o "$OUT/$(basename "$f" .c).o"
done
avr-g++ $F $CXX -Wall -Wextra -Werror -x c++ -c "$SK/car.ino" -o "$OUT/car.o"
for f in "$A"/cores/arduino/*.c; do avr-gcc $F -c "$f" -o "$OUT/core/$(basename "$f").o"; done
# WString.cpp (String, unused here) does not compile with Debian's avr-gcc 5.4 headers
for f in "$A"/cores/arduino/*.cpp; do
  [ "$(basename "$f")" = WString.cpp ] && continue
  avr-g++ $F $CXX -c "$f" -o "$OUT/core/$(basename "$f").o"
done
rm -f "$OUT/core.a"
avr-ar rcs "$OUT/core.a" "$OUT"/core/*.o
avr-gcc -mmcu=atmega328p -Os -Wl,--gc-sections "$OUT/car.o" "$OUT/fw.o" "$OUT/frame.o" \
  "$OUT/sha256.o" "$OUT/core.a" -o "$OUT/car.elf"
avr-objcopy -O ihex -R .eeprom "$OUT/car.elf" "$OUT/car.hex"
avr-size "$OUT/car.elf"
