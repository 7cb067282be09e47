"""CC-ISAC base station: V2EDA, echo synthesis and processing, beam management, MMFE tracking, and the BS nodes."""
