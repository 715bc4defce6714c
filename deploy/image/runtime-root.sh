#!/bin/sh
# The image's root filesystem, gathered into $1 inside the Dockerfile's build stage: the interpreter, its
# standard library, the shared libraries that it and the venv's extension modules load (as ldd resolves them),
# the service's venv and its user. No shell, no package manager, no perl: nothing the service never runs.
set -eu
root=$1
mkdir -p "$root/tmp" "$root/etc" "$root/usr/bin" "$root/usr/lib"
chmod 1777 "$root/tmp"
# merged /usr: /bin, /lib, /lib64 are links into /usr, as on the system the libraries were resolved on
for link in /bin /lib /lib64 /sbin; do
  if [ -L "$link" ]; then cp -P "$link" "$root$link"; fi
done
python=$(readlink -f /usr/bin/python3)  # /usr/bin/python3.X
stdlib=$("$python" -c 'import sysconfig; print(sysconfig.get_path("stdlib"))')  # /usr/lib/python3.X
cp -a /usr/bin/python3 "$python" "$root/usr/bin/"
cp -a "$stdlib" "$root/usr/lib/"
mkdir -p "$root/opt" && cp -a /opt/mgcn "$root/opt/"
# every library the interpreter and the extension modules need, under the name they are loaded by (in its
# folder under /usr) and as the file that name leads to; one that ldd cannot find fails the build
needed=$(mktemp)
find "$python" "$stdlib/lib-dynload" /opt/mgcn -type f \( -path "$python" -o -name '*.so*' \) -exec ldd {} + \
  >"$needed" 2>/dev/null || true  # ldd fails for the files in the list that are not dynamic objects
if grep 'not found' "$needed"; then
  echo "runtime-root.sh: the libraries above are not installed"; exit 1
fi
awk '$2 == "=>" && $3 ~ /^\// {print $3} $1 ~ /^\/.*ld-linux/ {print $1}' "$needed" | grep -v '^/opt/mgcn/' | sort -u \
  | while read -r library; do
      name="$(readlink -f "$(dirname "$library")")/$(basename "$library")"
      for file in "$name" "$(readlink -f "$library")"; do
        mkdir -p "$root$(dirname "$file")"
        cp -pP "$file" "$root$file"
      done
    done
rm "$needed"
cp -a /etc/ld.so.conf /etc/ld.so.conf.d /etc/nsswitch.conf "$root/etc/"
ldconfig -r "$root"
grep -E '^(root|mgcn):' /etc/passwd >"$root/etc/passwd"
grep -E '^(root|mgcn|nogroup):' /etc/group >"$root/etc/group"
