//! The release mark: which frames are settled, in two CRC'd slots written alternately, and
//! synced at most once a second (the module doc of [`super`] says what that costs after a
//! power cut).

use std::os::unix::fs::FileExt;

use super::format::{self, SLOT_LEN};
use super::{Spool, SpoolError, io_err};

impl Spool {
    /// Releases every frame with an index below `upto` (the server has them): moves the
    /// mark, deletes segments that are entirely released and writes the mark (not synced:
    /// see [`sync_mark`](Self::sync_mark)). Only committed frames can be released.
    ///
    /// # Errors
    /// The mark cannot be written.
    pub fn release(&mut self, upto: u64) -> Result<(), SpoolError> {
        let upto = upto.min(self.committed_end);
        if upto <= self.mark {
            return Ok(());
        }
        self.counters.frames_released += self.held() - self.count_from(upto);
        self.mark = upto;
        self.delete_released();
        self.write_mark()
    }

    pub(super) fn write_mark(&mut self) -> Result<(), SpoolError> {
        if self.mark == self.mark_written {
            return Ok(());
        }
        let generation = self.mark_generation + 1;
        let slot = format::encode_slot(generation, self.mark);
        let at = (generation % 2) * SLOT_LEN as u64;
        self.mark_file
            .write_all_at(&slot, at)
            .map_err(io_err("write", &self.mark_path))?;
        self.mark_generation = generation;
        self.mark_written = self.mark;
        self.mark_synced = false;
        Ok(())
    }

    /// Writes the mark if it moved (an eviction moves it too) and syncs it to disk.
    ///
    /// # Errors
    /// The mark cannot be written or synced.
    pub fn sync_mark(&mut self) -> Result<(), SpoolError> {
        self.write_mark()?;
        if !self.mark_synced {
            self.mark_file
                .sync_data()
                .map_err(io_err("sync", &self.mark_path))?;
            self.mark_synced = true;
        }
        Ok(())
    }
}
